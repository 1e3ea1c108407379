"""Distances on the wire -> metres: the decoder's lookup must equal the contract's rounding rule."""

import math

import numpy as np

from runtime.contract import CONTRACT_V1, quantise_distances
from runtime.links.mavlink_mapping import MavlinkMapper


def test_every_uint16_distance_decodes_as_the_contract_rounds_it():
    mapper = MavlinkMapper(CONTRACT_V1)
    max_cm = round(CONTRACT_V1.range_max_m * 100)
    cm = np.arange(0, 1 << 16)
    expected = quantise_distances(np.where(cm <= max_cm, cm * 0.01, np.inf), CONTRACT_V1)
    decoded = mapper._readings_m([int(c) for c in cm])
    assert len(decoded) == len(expected)
    mismatches = [int(c) for c, a, b in zip(cm, decoded, expected) if not (a == b or (math.isinf(a) and math.isinf(b)))]
    assert mismatches == []
    assert decoded[max_cm] == CONTRACT_V1.range_max_m and math.isinf(decoded[max_cm + 1])
