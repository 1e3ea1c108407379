"""Telling a partial model from a finished one.

``swarm-train`` writes ``model.pt`` at every checkpoint until the run ends (see
:mod:`training.runner`), so a run stopped by ``--max-episodes``, Ctrl-C or kill -9 leaves a model
that every command takes.  Such a model says so in its metrics summary (``partial``, ``episodes``
done, ``episodes_planned``), which ``swarm-export`` copies into the ONNX model's
``swarm.training_summary``; both ``swarm-eval`` and ``swarm-export`` warn with :func:`partial_note`.

Imports nothing heavy: ``swarm-eval`` of an ONNX model runs without torch.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

__all__ = ["partial_note", "training_summary_of"]


def partial_note(summary: Mapping[str, Any], source: object) -> str | None:
    """A one-line warning when ``summary`` (a model's metrics summary) is a partial run's, else None.

    Summaries written before models recorded it carry no ``partial`` key: finished models.
    """
    if not summary.get("partial"):
        return None
    done, planned = summary.get("episodes", "?"), summary.get("episodes_planned", "?")
    return (f"{source} is a partial model: training stopped after {done} of {planned} episodes "
            "(--max-episodes or an interrupt); its figures are not the finished policy's")


def training_summary_of(policy: object) -> Mapping[str, Any]:
    """The metrics summary behind a loaded policy: a model.pt's, an ONNX model's metadata, or {} (a rule)."""
    model = getattr(policy, "model", None)  # training.model_io.TorchPolicy
    if model is not None:
        return getattr(model, "metrics_summary", {}) or {}
    summary = getattr(policy, "training_summary", None)  # runtime.policy.OnnxPolicy
    return summary if isinstance(summary, Mapping) else {}
