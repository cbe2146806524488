import json
import re

import numpy as np
import pytest

from kept_lib.vlm.contract import HORIZON_KEYS, FailureReason, format_trajectory, parse_trajectory


def _traj(rng):
    return rng.uniform(-50, 80, 6), rng.uniform(-20, 20, 6), rng.uniform(0, 30, 6)


def test_format_is_the_contract():
    txt = format_trajectory([1.04, 2, 3, 4, 5, 6], [-0.04, 0, 0, 0, 0, 1.25], [10 / 3.6] * 6)
    obj = json.loads(txt)
    assert list(obj) == list(HORIZON_KEYS) == ["0.5 seconds", "1.0 seconds", "1.5 seconds", "2.0 seconds", "2.5 seconds", "3.0 seconds"]
    assert obj["0.5 seconds"] == {"x": 1.0, "y": 0.0, "velocity": 10.0}
    assert txt.startswith('{"0.5 seconds": {"x": 1.0, "y": 0.0, "velocity": 10.0}, ')
    for num in re.findall(r"-?\d+\.\d+", txt.replace(" seconds", "")):
        assert len(num.split(".")[1]) == 1


def test_round_trip_random_trajectories():
    rng = np.random.RandomState(0)
    for _ in range(200):
        x, y, s = _traj(rng)
        r = parse_trajectory(format_trajectory(x, y, s))
        assert r.ok and r.reason is None
        np.testing.assert_allclose(r.x, x, atol=0.05 + 1e-9)
        np.testing.assert_allclose(r.y, y, atol=0.05 + 1e-9)
        np.testing.assert_allclose(r.speed_mps * 3.6, s * 3.6, atol=0.05 + 1e-9)


def test_format_clamps_and_rejects():
    txt = format_trajectory([5000, 0, 0, 0, 0, 0], [0] * 6, [-1] * 6)
    obj = json.loads(txt)
    assert obj["0.5 seconds"]["x"] == 999.9 and obj["0.5 seconds"]["velocity"] == 0.0
    with pytest.raises(ValueError):
        format_trajectory([np.nan] * 6, [0] * 6, [0] * 6)
    with pytest.raises(ValueError):
        format_trajectory([0] * 5, [0] * 6, [0] * 6)


def test_tolerant_variants_parse():
    base = format_trajectory([1, 2, 3, 4, 5, 6], [0] * 6, [5] * 6)
    variants = [
        "```json\n" + base + "\n```",
        "Sure! Here is the plan: " + base + " Drive safely.",
        base[:-2] + ",},}",  # trailing commas
        base.replace('"', "'"),  # single quotes
        base.replace('"x": 1.0', '"x": "1.0"'),  # number as string
        json.dumps({"trajectory": json.loads(base)}),  # one wrapper level
        base.replace(" seconds", "s"),
        json.dumps(json.loads(base), indent=2),
    ]
    for v in variants:
        r = parse_trajectory(v)
        assert r.ok, (v, r)
        np.testing.assert_allclose(r.x, [1, 2, 3, 4, 5, 6])


def test_typed_failure_reasons():
    base = json.loads(format_trajectory([1, 2, 3, 4, 5, 6], [0] * 6, [5] * 6))
    missing = dict(base)
    del missing["3.0 seconds"]
    extra = dict(base, **{"3.5 seconds": base["3.0 seconds"]})
    no_vel = json.loads(json.dumps(base))
    del no_vel["1.0 seconds"]["velocity"]
    bad = json.loads(json.dumps(base))
    bad["1.0 seconds"]["x"] = "fast"
    cases = {
        "": FailureReason.EMPTY,
        "   ": FailureReason.EMPTY,
        "I cannot answer.": FailureReason.NO_JSON,
        format_trajectory([1] * 6, [0] * 6, [1] * 6)[:-20]: FailureReason.TRUNCATED,
        "{this is not json}": FailureReason.BAD_JSON,
        json.dumps(missing): FailureReason.MISSING_KEY,
        json.dumps(no_vel): FailureReason.MISSING_KEY,
        json.dumps(extra): FailureReason.WRONG_COUNT,
        json.dumps([base["0.5 seconds"]] * 4): FailureReason.MISSING_KEY,  # a bare list: its first pose has no horizons
        json.dumps(bad): FailureReason.BAD_NUMBER,
        json.dumps(base).replace("1.0,", "NaN,", 1): FailureReason.BAD_NUMBER,
    }
    for text, reason in cases.items():
        r = parse_trajectory(text)
        assert not r.ok and r.x is None
        assert r.reason is reason, (text[:60], r)


def test_never_raises_on_garbage():
    rng = np.random.RandomState(1)
    base = format_trajectory([1, 2, 3, 4, 5, 6], [0] * 6, [5] * 6)
    alphabet = list('{}[]":,.-0123456789 xyvelocitysnd\'`\n\\') + ["NaN", "Infinity", "null", "true"]
    for i in range(500):
        if i % 2:
            s = "".join(rng.choice(alphabet, size=rng.randint(0, 120)))
        else:  # corrupt a valid answer
            chars = list(base)
            for _ in range(rng.randint(1, 5)):
                chars[rng.randint(len(chars))] = rng.choice(alphabet)
            s = "".join(chars)
        r = parse_trajectory(s)
        assert isinstance(r.ok, bool)
        if r.ok:
            assert r.x.shape == r.y.shape == r.speed_mps.shape == (6,)
            assert np.all(np.isfinite(r.x)) and np.all(np.isfinite(r.speed_mps))
        else:
            assert isinstance(r.reason, FailureReason)
    assert not parse_trajectory(None).ok
