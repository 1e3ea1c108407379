"""One million inputs through the C firmware's parsers under AddressSanitizer and UBSan: nothing crashes.

The six classes of :func:`tests.support.firmware_corpus.fuzz_classes` (MAVLink signed with
only unsigned and forged input, signed with genuine input and mutations, unsigned datagrams
and serial streams; CAN authenticated with only unauthenticated and forged input, classic and
FD plain): no sanitizer finding (the driver aborts on the first), nothing unsigned or forged
acted on, every datagram counted somewhere (malformed, rejected, ignored, echo, heartbeat,
command), oversize datagrams and over-budget ones seen.
"""

from __future__ import annotations

import pytest

from tests.support.firmware_corpus import fuzz_classes, run_fuzz_class

pytestmark = pytest.mark.slow

INPUTS = 1_000_000


def test_a_million_inputs_crash_nothing_and_nothing_unsigned_or_forged_is_acted_on(sanitized_program, tmp_path):
    results = [run_fuzz_class(sanitized_program, cls, int(INPUTS * cls.share), seed, tmp_path)
               for seed, cls in enumerate(fuzz_classes(), start=1)]
    for r in results:
        assert not r.crashed, f"{r.name}: {r.stderr}"
        assert r.returncode == 0, f"{r.name}: an invariant broke: {r.stderr}"
        assert r.summary["inputs"] == r.inputs and r.summary["uncounted_datagrams"] == 0
    assert sum(r.inputs for r in results) == INPUTS
    by_name = {r.name: r.summary for r in results}
    assert by_name["mavlink signed, unsigned+forged only"]["acted_on"] == 0
    assert by_name["can authenticated, unauthenticated+forged only"]["acted_on"] == 0
    assert by_name["mavlink signed, unsigned+forged only"]["oversize"] > 0
    assert by_name["mavlink signed, unsigned+forged only"]["over_budget"] > 0
    assert by_name["mavlink unsigned, datagrams and stream"]["acted_on"] > 0, "genuine unsigned commands do act"
