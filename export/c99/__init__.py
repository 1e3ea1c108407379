"""``swarm-export --target c99``: the whole decision as dependency-free C99, proven against the Python.

* :mod:`export.c99.network` -- the Q-network's arrays from a model.pt or an .onnx (and int8 quantisation);
* :mod:`export.c99.codegen` -- the C text (``templates/`` holds the hand-written part);
* :mod:`export.c99.toolchain` -- compiling it: the host library, strict builds, Cortex-M4F sizes, timing;
* :mod:`export.c99.binding` -- ctypes access to the C feature step, window and decision (checks, tests, benchmarks);
* :mod:`export.c99.checks` -- parity with the ONNX model, feature equality with the Python contract;
* :mod:`export.c99.footprint` -- the footprint report (flash, RAM, FLOPs, time per decision);
* :mod:`export.c99.exporter` -- the export itself: folder, files, checks, footprint, sealed manifest.

The runtime side (loading the library) is :mod:`runtime.policy_c`; docs/c99_export.md is the user's guide.
"""
