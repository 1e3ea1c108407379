#!/usr/bin/env python3
"""Regenerate runtime/links/dialect/swarm.py from swarm.xml with pymavlink's mavgen.

Usage::

    python scripts/gen_mavlink_dialect.py           # write runtime/links/dialect/swarm.py
    python scripts/gen_mavlink_dialect.py --check   # exit 1 if the committed module is stale

MAVLink 2 (wire protocol 2.0), Python.  ``swarm.xml`` includes ``common.xml``; the
include is resolved against the message definitions shipped inside the installed
pymavlink (copied next to ``swarm.xml`` in a temporary folder), so the generated
module matches the pymavlink the runtime runs with.  The generated file holds all of
common.xml (about 1.8 MB, the same as pymavlink's own ``dialects/v20/common.py``).
"""

from __future__ import annotations

import argparse
import contextlib
import filecmp
import io
import shutil
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DIALECT_DIR = ROOT / "runtime" / "links" / "dialect"
XML = DIALECT_DIR / "swarm.xml"
OUTPUT = DIALECT_DIR / "swarm.py"
#: definitions swarm.xml needs, transitively (common.xml includes standard.xml, which includes minimal.xml)
INCLUDED = ("common.xml", "standard.xml", "minimal.xml")
#: above this the generated module is suspicious (common.xml alone generates ~1.8 MB)
MAX_REASONABLE_BYTES = 3_000_000


def generate(output: Path) -> None:
    import pymavlink
    from pymavlink.generator import mavgen, mavparse

    definitions = Path(pymavlink.__file__).resolve().parent / "dialects" / "v20"
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        shutil.copy(XML, work / XML.name)
        for name in INCLUDED:
            shutil.copy(definitions / name, work / name)
        opts = mavgen.Opts(
            str(work / "swarm"), wire_protocol=mavparse.PROTOCOL_2_0, language="Python3", validate=True
        )
        chatter = io.StringIO()
        with contextlib.redirect_stdout(chatter), contextlib.redirect_stderr(chatter):
            ok = mavgen.mavgen(opts, [str(work / XML.name)])
        generated = work / "swarm.py"
        if ok is False or not generated.exists():
            sys.stderr.write(chatter.getvalue())
            raise SystemExit(f"mavgen failed on {XML}")
        shutil.copy(generated, output)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="only check that the committed module is up to date")
    args = parser.parse_args(argv)
    if args.check:
        with tempfile.TemporaryDirectory() as tmp:
            fresh = Path(tmp) / "swarm.py"
            generate(fresh)
            if not OUTPUT.exists() or not filecmp.cmp(fresh, OUTPUT, shallow=False):
                print(f"{OUTPUT.relative_to(ROOT)} is stale: run scripts/gen_mavlink_dialect.py")
                return 1
        print(f"{OUTPUT.relative_to(ROOT)} is up to date")
        return 0
    generate(OUTPUT)
    size = OUTPUT.stat().st_size
    print(f"wrote {OUTPUT.relative_to(ROOT)} ({size / 1e6:.2f} MB)")
    if size > MAX_REASONABLE_BYTES:
        print(f"warning: generated module is larger than {MAX_REASONABLE_BYTES / 1e6:.1f} MB", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
