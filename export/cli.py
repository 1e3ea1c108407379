"""``swarm-export``'s command line, apart from the exporter so that ``--help`` needs no torch.

The robot-only install (``pip install .``) has no torch: the command still answers ``--help``
and says which extra an export needs (``runtime.cli_args.missing_extra_message``).
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

from runtime.cli_args import (
    EXIT_INTERNAL, add_signing_key_option, command, command_parser, positive_int, setup_logging,
)
from runtime.errors import ConfigError

__all__ = ["DEFAULT_OPSET", "EXPORT_TARGETS", "main"]

log = logging.getLogger("export.onnx_export")

DEFAULT_OPSET = 17
#: what swarm-export writes: an ONNX model, or a folder of C99 sources (export.c99)
EXPORT_TARGETS = ("onnx", "c99")


@command("swarm-export")
def main(argv: list[str] | None = None) -> int:
    parser = command_parser(
        "swarm-export", "Export a trained model.pt to a self-describing ONNX policy and check parity with torch.",
    )
    parser.add_argument("model", type=Path, help="model.pt written by swarm-train (--target c99 also takes an exported .onnx)")
    parser.add_argument("-o", "--output", type=Path, default=None,
                        help="output .onnx, or the folder for --target c99 (default: beside the model)")
    parser.add_argument("--opset", type=int, default=DEFAULT_OPSET, help=f"ONNX opset (default {DEFAULT_OPSET})")
    parser.add_argument("--check", action="store_true", help="only check an existing export against the model (no writing)")
    parser.add_argument("--windows", type=positive_int, default=12000, help="parity windows (>= 10000 recommended)")
    add_signing_key_option(parser, "the swarm key (as swarm-runtime --signing-key): also sign the model with it")
    parser.add_argument("--target", choices=EXPORT_TARGETS, default="onnx",
                        help="onnx: one .onnx file (default); c99: a folder of dependency-free C99 for a "
                             "microcontroller, built and checked here (docs/c99_export.md)")
    parser.add_argument("--quantize", choices=("none", "int8"), default="none",
                        help="--target c99: int8 weights, one scale per output channel (default none: float32)")
    parser.add_argument("--force", action="store_true",
                        help="--target c99: write into an output folder that holds other files (they are left alone)")
    args = parser.parse_args(argv)
    setup_logging(args, default=logging.WARNING)
    if args.target == "c99":
        from export.c99.exporter import c99_main

        return c99_main(args)
    if args.quantize != "none" or args.force:
        raise ConfigError("--quantize and --force apply to --target c99 only")
    if not 7 <= args.opset <= 21:
        raise ConfigError(f"--opset must be between 7 and 21; got {args.opset}")
    key = None
    if args.signing_key is not None:
        from runtime.keys import load_signing_key

        key = load_signing_key(None, args.signing_key)
    import torch

    from export.onnx_export import check_parity, export_onnx
    from runtime.contract import CONTRACT_V1
    from runtime.files import check_output_path
    from runtime.model_integrity import file_sha256, read_seal
    from training.model_io import load_model

    model = load_model(args.model)
    from training.partial import partial_note

    if (note := partial_note(model.metrics_summary, args.model)) is not None:
        log.warning("%s; exporting it all the same", note)
    out = args.output if args.output is not None else args.model.with_suffix(".onnx")
    if args.check:
        if not out.exists():
            raise ConfigError(f"--check: {out} does not exist; export first")
    else:
        check_output_path(out)
        export_onnx(model, out, opset=args.opset, swarm_key=key)
        print(f"wrote {out} (opset {args.opset}, task {model.task}, contract {CONTRACT_V1.fingerprint()}"
              f"{', signed' if key is not None else ''})")
    data = out.read_bytes()
    seal = read_seal(data)
    sealed = "sealed" if seal is not None and seal.digest == seal.covered_sha256 else "NOT sealed"
    print(f"sha256 {file_sha256(data)}  {out}  ({sealed}; swarm-runtime --model-sha256 takes this digest)")
    # the rollouts run the network on a few windows at a time: more threads only wait for each other
    # (26 ms a step instead of 0.6 ms with two threads on a busy 2-core machine), as in swarm-eval
    torch.set_num_threads(1)
    rollout = max(1, int(args.windows * 2 / 3))
    if not args.quiet:  # the check is silent for 5-60 s
        print(f"swarm-export: checking parity with torch over {args.windows} windows "
              f"({rollout} from twin rollouts) ...", file=sys.stderr, flush=True)
    report = check_parity(model, out, rollout=rollout, random=max(1, args.windows - rollout))
    print(report.text())
    if not report.ok:
        print("swarm-export: error: parity check FAILED", file=sys.stderr)
        return EXIT_INTERNAL
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
