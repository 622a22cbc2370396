"""First-order plant, reference signals and the payload codec against first principles."""

from __future__ import annotations

import math
import os
import signal

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.algorithms.discretize import zoh_first_order, zoh_first_order_scipy
from services.algorithms.plants.first_order import FirstOrderPlant
from services.algorithms.references.signals import Reference, validate_components, value
from services.core import codec


def test_plant_step_response_is_exact_at_the_samples():
    p = FirstOrderPlant(ts=0.05, a=1 / 1.4, b=1.01)
    s = p.initial_state()
    ys = []
    for k in range(200):
        ys.append(p.output(s, k))
        s = p.step(s, 2.0, k)
    t = np.arange(200) * 0.05
    exact = 2.0 * 1.01 * 1.4 * (1 - np.exp(-t / 1.4))  # G(s) = 1.01*1.4/(1.4 s + 1), 2 V step
    assert np.max(np.abs(np.array(ys) - exact)) < 1e-12


@pytest.mark.parametrize("a,b,ts", [(0.714, 1.01, 1e-4), (5.0, 2.0, 0.1), (1e-9, 1.0, 0.01)])
def test_closed_form_zoh_equals_scipy(a: float, b: float, ts: float):
    phi, gam = zoh_first_order(a, b, ts)
    sphi, sgam = zoh_first_order_scipy(a, b, ts)
    assert phi == pytest.approx(sphi, rel=1e-14) and gam == pytest.approx(sgam, rel=1e-9)


def test_the_plants_zoh_is_scipy_cont2discrete_to_the_bit():
    """zoh_first_order_scipy calls the matrix exponential cont2discrete(method="zoh") takes,
    without importing scipy.signal: the same bits, for the experiments' plants and a seeded
    spread of a (stable, unstable, ~0), b and ts."""
    from scipy.signal import cont2discrete

    rng = np.random.default_rng(20261223)
    cases = [(0.7142857142857143, 1.01, 1e-4), (0.7142857142857143, 1.01, 0.01), (5.0, 2.0, 0.1),
             (1e-9, 1.0, 0.01), (0.0, 1.0, 0.1), (-2.0, 3.0, 0.5)]
    cases += [(float(s * 10.0 ** e), float(10.0 ** f), float(10.0 ** g)) for s, e, f, g in zip(
        rng.choice([-1.0, 1.0], 200), rng.uniform(-9, 2, 200), rng.uniform(-6, 3, 200),
        rng.uniform(-6, -1, 200), strict=True)]
    for a, b, ts in cases:
        ad, bd, _, _, _ = cont2discrete(
            (np.array([[-a]]), np.array([[b]]), np.eye(1), np.zeros((1, 1))), ts, method="zoh")
        assert zoh_first_order_scipy.__wrapped__(a, b, ts) == (float(ad[0, 0]), float(bd[0, 0])), (a, b, ts)


def test_load_disturbance_shifts_the_steady_state_by_b_over_a():
    p = FirstOrderPlant(ts=0.01, a=2.0, b=3.0, load=0.5)
    s = p.initial_state()
    for k in range(5000):
        s = p.step(s, 1.0, k)
    assert s.y == pytest.approx(3.0 / 2.0 * 1.5, rel=1e-9)


def test_operating_point_nonlinearity_gain_and_pole_vary_and_static_curve_is_concave():
    p = FirstOrderPlant(ts=0.01, nonlinear=True)
    a0, b0 = p.local_params(0.0)
    a1, b1 = p.local_params(2.0)
    assert a1 > a0 and b1 < b0  # pole grows, gain falls with the operating point
    finals = []
    for u in (0.5, 1.0, 1.5, 2.0):
        s = p.initial_state()
        for k in range(3000):
            s = p.step(s, u, k)
        finals.append(s.y)
    slopes = np.diff(finals)
    assert np.all(slopes > 0) and np.all(np.diff(slopes) < 0)  # monotone and concave


def test_noise_is_seeded_per_tick_and_has_the_requested_spread():
    p = FirstOrderPlant(ts=0.01, noise_std=0.1, seed=3)
    s = p.initial_state()
    a = np.array([p.output(s, k) for k in range(4000)])
    b = np.array([p.output(s, k) for k in reversed(range(4000))])[::-1]
    assert np.array_equal(a, b)  # tick k's noise does not depend on evaluation order
    assert a.std() == pytest.approx(0.1, rel=0.05) and abs(a.mean()) < 0.01


def test_reference_components_and_sum():
    sq = validate_components([{"kind": "square", "low": 1, "high": 2, "period": 10}])
    assert [value(sq, t) for t in (0, 4.99, 5.0, 9.99, 10.0)] == [2, 2, 1, 1, 2]
    st = validate_components([{"kind": "step", "t0": 1.0, "final": 3}])
    assert value(st, 0.99) == 0 and value(st, 1.0) == 3
    sn = validate_components([{"kind": "sine", "offset": 12, "amplitude": 3, "frequency": 0.01}])
    assert value(sn, 25.0) == pytest.approx(15.0)
    both = sq + sn
    assert value(both, 25.0) == pytest.approx(value(sq, 25.0) + value(sn, 25.0))


def test_random_reference_is_bounded_held_and_reproducible():
    comps = [{"kind": "random", "low": 0, "high": 1, "hold": 0.5, "seed": 11}]
    ref = Reference(comps, 0.01)
    vals = np.array([ref.at(k) for k in range(1000)])
    assert vals.min() >= 0 and vals.max() <= 1
    assert len(np.unique(vals)) == 20  # a new value every 50 ticks
    assert np.array_equal(vals, [Reference(comps, 0.01).at(k) for k in range(1000)])
    other = Reference([{**comps[0], "seed": 12}], 0.01)
    assert not np.array_equal(vals, [other.at(k) for k in range(1000)])


def test_reference_change_applies_from_the_given_tick():
    ref = Reference([{"kind": "constant", "value": 1}], 0.1)
    ref.replace_from(10, [{"kind": "constant", "value": 5}])
    assert [ref.at(k) for k in (0, 9, 10, 50)] == [1, 1, 5, 5]


_num = st.floats(-10, 10, allow_nan=False)
_pos = st.floats(0.011, 7.0)
COMPONENT = st.one_of(
    st.builds(lambda v: {"kind": "constant", "value": v}, _num),
    st.builds(lambda t0, a, b: {"kind": "step", "t0": t0, "initial": a, "final": b},
              st.floats(0, 3), _num, _num),
    st.builds(lambda lo, hi, p, t0, d: {"kind": "square", "low": lo, "high": hi, "period": p,
                                        "t0": t0, "duty": d},
              _num, _num, _pos, st.floats(0, 2), st.floats(0.05, 0.95)),
    st.builds(lambda o, a, f, t0: {"kind": "sine", "offset": o, "amplitude": a, "frequency": f,
                                   "t0": t0}, _num, _num, _pos, st.floats(-1, 1)),
    st.builds(lambda lo, w, h, seed: {"kind": "random", "low": lo, "high": lo + w, "hold": h,
                                      "seed": seed}, _num, st.floats(0, 5), _pos, st.integers(0, 2**31)),
)


@given(st.lists(COMPONENT, min_size=1, max_size=3), st.sampled_from([1e-4, 0.01, 0.05, 0.25]),
       st.lists(st.tuples(st.integers(0, 400), st.lists(COMPONENT, min_size=1, max_size=2)),
                max_size=2))
@settings(max_examples=60, deadline=None)
def test_reference_series_is_at_tick_by_tick_to_the_bit(comps, ts, events) -> None:
    ref = Reference(comps, ts, events)
    n = 350
    assert np.array_equal(ref.series(n), np.array([ref.at(k) for k in range(n)]))


@pytest.mark.parametrize("comps,where", [
    ([{"kind": "square"}], "[0].period"),
    ([{"kind": "sine", "frequency": -1}], "[0].frequency"),
    ([{"kind": "wave"}], "[0].kind"),
    ([{"kind": "random", "low": 2.0, "high": 1.0, "hold": 1.0}], "[0].high"),
    ([{"kind": "step", "speed": 3}], "unknown field"),
    ([{"kind": "constant", "value": math.nan}], "[0].value"),
])
def test_bad_reference_names_the_field(comps, where):
    with pytest.raises(ValueError, match=__import__("re").escape(where)):
        validate_components(comps)


def test_codec_round_trip_and_rejections():
    ok = codec.decode(codec.encode({"k": 3, "t": 0.03, "y": 1, "extra": "x"}), codec.Y_FIELDS)
    assert ok == {"k": 3, "t": 0.03, "y": 1.0} and isinstance(ok["y"], float)
    cases = {
        b"\xc1": "malformed",
        msgpack.packb([1]): "not_a_map",
        msgpack.packb({"k": 1, "t": 0.0}): "missing_field",
        msgpack.packb({"k": 1.0, "t": 0.0, "y": 1.0}): "wrong_type",
        msgpack.packb({"k": True, "t": 0.0, "y": 1.0}): "wrong_type",
        msgpack.packb({"k": 1, "t": 0.0, "y": math.inf}): "non_finite",
        msgpack.packb({"k": -2, "t": 0.0, "y": 1.0}): "negative_tick",
        msgpack.packb({"k": 1, "t": "now", "y": 1.0}): "wrong_type",
    }
    for raw, reason in cases.items():
        with pytest.raises(codec.Reject) as ei:
            codec.decode(raw, codec.Y_FIELDS)
        assert ei.value.reason == reason, raw


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_stop_signal_during_a_decode_stops_the_service(monkeypatch, sig: signal.Signals) -> None:
    """The handler runs wherever the main thread is; inside decode_any's catch-all for msgpack's
    garbage errors it must not become a "malformed" reject (it did: a controller resumed from
    SIGSTOP with a backlog to decode swallowed its SIGTERM and never exited)."""
    from services.core import runtime

    real = msgpack.unpackb

    def unpack_then_signal(*a, **kw):  # the signal arrives while the payload is decoded
        out = real(*a, **kw)
        os.kill(os.getpid(), sig)
        return out

    before = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    monkeypatch.setattr(codec.msgpack, "unpackb", unpack_then_signal)
    try:
        runtime.install_stop_handlers()
        with pytest.raises(runtime.Stop):
            for _ in range(100):  # the handler runs at the next bytecode: inside the try
                codec.decode_any(codec.encode({"k": 1}))
    finally:
        for s, h in before.items():
            signal.signal(s, h)
