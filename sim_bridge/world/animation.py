"""A recorded episode as a GIF or MP4: the top view moving, beside D_T/n over time.

``swarm-eval --animation`` and ``swarm-sil --animation`` write one with
:func:`write_animation` from the poses they record anyway (``[T, n, 3]``: x_m, y_m, yaw_rad
at every tick, the start included).  Each frame shows the robots (body-sized discs with a
heading line), the path each has driven so far, the neighbour links of
:func:`sim_bridge.world.top_view.neighbour_links`, and on the right the task's D_T/n with the
frame's tick marked.

GIF goes through matplotlib's Pillow writer (Pillow comes with matplotlib); MP4 needs an
``ffmpeg`` program on the PATH.  :func:`check_animation_path` refuses an unknown suffix or
an MP4 without ffmpeg before a run spends any time.  Long episodes are subsampled to at
most ``AnimationConfig.max_frames`` evenly spaced ticks (the last tick always shown).
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from runtime.contract import CONTRACT_V1, Contract
from runtime.errors import ConfigError
from runtime.files import atomic_output, check_output_path
from sim_bridge.world.top_view import discrepancy_series, neighbour_links

__all__ = ["ANIMATION_SUFFIXES", "AnimationConfig", "check_animation_path", "write_animation"]

#: the file kinds an animation can be written as, and the matplotlib writer of each
ANIMATION_SUFFIXES = {".gif": "pillow", ".mp4": "ffmpeg"}


@dataclass(frozen=True)
class AnimationConfig:
    """How an animation looks: frame rate, frame budget and size in pixels."""

    fps: int = 10
    max_frames: int = 150
    width_px: int = 880
    height_px: int = 400
    dpi: int = 80


def check_animation_path(path: str | os.PathLike[str]) -> Path:
    """``path`` as a Path if an animation can be written there; else a one-line :class:`ConfigError`."""
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in ANIMATION_SUFFIXES:
        known = ", ".join(ANIMATION_SUFFIXES)
        raise ConfigError(f"--animation {p}: unknown file kind {suffix or '(no suffix)'!r}; give one of {known}")
    if ANIMATION_SUFFIXES[suffix] == "ffmpeg" and shutil.which("ffmpeg") is None:
        raise ConfigError(f"--animation {p}: MP4 needs the ffmpeg program, which this machine lacks; "
                          f"{', '.join(s for s, w in ANIMATION_SUFFIXES.items() if w != 'ffmpeg')} is available")
    return check_output_path(p)


def frame_ticks(n_ticks: int, max_frames: int) -> np.ndarray:
    """At most ``max_frames`` evenly spaced ticks of ``0..n_ticks-1``, first and last included."""
    count = max(1, min(n_ticks, max_frames))
    return np.unique(np.linspace(0, n_ticks - 1, count).round().astype(int))


def write_animation(
    trajectory: np.ndarray | list,
    path: str | os.PathLike[str],
    *,
    task: str,
    title: str = "",
    discrepancy_per_robot: np.ndarray | list | None = None,
    config: AnimationConfig = AnimationConfig(),
    contract: Contract = CONTRACT_V1,
) -> Path:
    """Write the episode ``trajectory`` [T, n, 3] to ``path`` (.gif or .mp4), atomically.

    ``discrepancy_per_robot`` [T]: D_T/n at each recorded tick (None: computed from the
    task's discrepancy).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib import animation
    from matplotlib.collections import EllipseCollection, LineCollection

    target = check_animation_path(path)
    traj = np.asarray(trajectory, dtype=np.float64)
    if traj.ndim != 3 or traj.shape[2] < 3 or len(traj) < 1:
        raise ConfigError(f"an animation needs poses [T, n, 3]; got shape {traj.shape}")
    series = (discrepancy_series(task, traj) if discrepancy_per_robot is None
              else np.asarray(discrepancy_per_robot, dtype=np.float64))
    ticks = frame_ticks(len(traj), config.max_frames)
    radius = contract.body_diameter_m / 2
    lo = traj[:, :, :2].min(axis=(0, 1)) - 3 * radius
    hi = traj[:, :, :2].max(axis=(0, 1)) + 3 * radius

    fig, (top, plot) = plt.subplots(1, 2, figsize=(config.width_px / config.dpi, config.height_px / config.dpi),
                                    dpi=config.dpi, gridspec_kw={"width_ratios": [1.15, 1]})
    top.set_xlim(lo[0], hi[0])
    top.set_ylim(lo[1], hi[1])
    top.set_aspect("equal")
    top.set_xlabel("x (m)")
    top.set_ylabel("y (m)")
    top.tick_params(labelsize=7)
    trails = LineCollection([], colors="0.7", linewidths=0.6)
    links = LineCollection([], colors="tab:blue", linewidths=0.8, alpha=0.6)
    headings = LineCollection([], colors="tab:red", linewidths=1.4)
    bodies = EllipseCollection(np.full(traj.shape[1], 2 * radius), np.full(traj.shape[1], 2 * radius),
                               np.zeros(traj.shape[1]), units="xy", offsets=traj[0, :, :2],
                               offset_transform=top.transData, facecolors="black")
    for artist in (trails, links, bodies, headings):
        top.add_collection(artist)
    clock = top.set_title("", fontsize=9)

    plot.plot(np.arange(len(series)), series, color="0.75", lw=1.0)
    (done,) = plot.plot([], [], color="tab:green", lw=1.6)
    (now,) = plot.plot([], [], "o", color="tab:green", markersize=5)
    plot.set_yscale("symlog", linthresh=1.0)
    plot.set_ylim(bottom=0.0)
    plot.set_xlabel("tick")
    plot.set_ylabel("D_T / n")
    plot.grid(alpha=0.3)
    plot.tick_params(labelsize=7)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()

    def draw(t: int) -> None:
        poses = traj[t]
        xy = poses[:, :2]
        trails.set_segments([traj[: t + 1, i, :2] for i in range(traj.shape[1])])
        links.set_segments([np.stack([xy[i], xy[j]]) for i, j in neighbour_links(xy, contract=contract)])
        tip = xy + 1.8 * radius * np.stack([np.cos(poses[:, 2]), np.sin(poses[:, 2])], axis=1)
        headings.set_segments(np.stack([xy, tip], axis=1))
        bodies.set_offsets(xy)
        done.set_data(np.arange(t + 1), series[: t + 1])
        now.set_data([t], [series[t]])
        clock.set_text(f"tick {t}  D_T/n {series[t]:.2f}")

    writer_name = ANIMATION_SUFFIXES[target.suffix.lower()]
    writer = (animation.PillowWriter(fps=config.fps) if writer_name == "pillow"
              else animation.FFMpegWriter(fps=config.fps, codec="libx264", extra_args=["-pix_fmt", "yuv420p"]))
    try:
        with atomic_output(target) as tmp:
            # the writers choose the file format by the name's suffix: write a sibling, then move it in
            staged = tmp.with_name(tmp.name + target.suffix.lower())
            try:
                with writer.saving(fig, str(staged), config.dpi):
                    for t in ticks.tolist():
                        draw(t)
                        writer.grab_frame()
                os.replace(staged, tmp)
            finally:
                if staged.exists():
                    staged.unlink()
    finally:
        plt.close(fig)
    return target
