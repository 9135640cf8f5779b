"""The steady-state API of edge.core (what the fused step of the streaming features uses):
FilterBank.block_step, BlockCovariance.push_block / next_block_ends_window /
window_covariance and TangentMap.apply give what the general calls give, bit for bit."""

import numpy as np
import pytest

from edge.core.covariance import BlockCovariance
from edge.core.filters import FilterBank
from edge.core.tangent import TangentMap, invsqrtm


def bank_of(spec):
    return FilterBank(spec.preprocess_sos, spec.band_sos, spec.n_channels,
                      scale=np.linspace(0.5, 2.0, spec.n_bands * spec.n_channels).reshape(
                          spec.n_bands, spec.n_channels), last_row=0.125)


def test_block_step_equals_process_bit_for_bit_across_lengths(specs):
    spec = specs["paper"]
    x = 20.0 * np.random.default_rng(0).standard_normal((8, 2000))
    a, b = bank_of(spec), bank_of(spec)
    run, commit = a.block_step(50)
    pos = 0
    for n in [50, 50, 7, 50, 120, 50, 50, 3, 50]:
        chunk = x[:, pos : pos + n]
        want = b.process(chunk).copy()
        if n == 50:
            y, y_t = run(chunk)
            commit()
            np.testing.assert_array_equal(y_t, y.transpose(0, 2, 1))
        else:
            y = a.process(chunk)
        np.testing.assert_array_equal(y, want)
        pos += n


def test_a_block_step_not_committed_leaves_the_state(specs):
    spec = specs["simplified"]
    x = np.random.default_rng(1).standard_normal((8, 200))
    a, b = bank_of(spec), bank_of(spec)
    run, commit = a.block_step(25)
    for bank in (a, b):
        bank.process(x[:, :25])
    run(100.0 * x[:, 25:50])  # refused: never committed
    np.testing.assert_array_equal(a.process(x[:, 25:50]), b.process(x[:, 25:50]))
    y, _ = run(x[:, 50:75])
    commit()
    np.testing.assert_array_equal(y, b.process(x[:, 50:75]))


def test_the_block_step_survives_cache_clears(specs):
    spec = specs["paper"]
    x = np.random.default_rng(2).standard_normal((8, 600))
    a, b = bank_of(spec), bank_of(spec)
    a.CACHE = b.CACHE = 2
    run, commit = a.block_step(50)
    pos = 0
    for n in [50, 3, 4, 5, 50, 6, 7, 50]:
        chunk = x[:, pos : pos + n]
        want = b.process(chunk).copy()
        if n == 50:
            y, _ = run(chunk)
            commit()
        else:
            y = a.process(chunk)
        np.testing.assert_array_equal(y, want)
        pos += n


@pytest.mark.parametrize("n", [0, 65])
def test_block_step_takes_only_the_matrix_form_lengths(specs, n):
    with pytest.raises(ValueError, match="block_max"):
        bank_of(specs["paper"]).block_step(n)


@pytest.mark.parametrize("step", [50, 25, 10])
def test_push_block_equals_push_bit_for_bit(step):
    rng = np.random.default_rng(step)
    x = rng.standard_normal((3, 8, 1200)) * np.arange(1, 9)[:, None]
    a, b = BlockCovariance(3, 8, 150, step), BlockCovariance(3, 8, 150, step)
    want = {}
    got = {}
    for i in range(0, 1200, step):
        seg = x[..., i : i + step]
        a.push(seg, lambda end, c: want.__setitem__(end, c.copy()))
        aug = b.work(step)
        aug[:, :8] = seg
        ends = b.next_block_ends_window()
        end = b.push_block(aug, aug.transpose(0, 2, 1))
        assert end == i + step - 1 == b.n_seen - 1
        if ends:
            got[end] = b.window_covariance().copy()
    assert sorted(got) == sorted(want) == list(range(149, 1200, step))
    for end, covs in want.items():
        np.testing.assert_array_equal(got[end], covs)


def test_next_block_ends_window_only_at_a_block_boundary():
    bc = BlockCovariance(1, 2, 6, 6)
    assert bc.block == 6 and bc.next_block_ends_window()
    bc.push(np.ones((1, 2, 2)), lambda *_: None)
    assert not bc.next_block_ends_window()  # a block is being filled
    bc.push(np.ones((1, 2, 4)), lambda *_: None)
    assert bc.next_block_ends_window()
    window_then_step = BlockCovariance(1, 2, 4, 2)  # block 2: windows end every block
    assert not window_then_step.next_block_ends_window()  # the first window needs 4
    window_then_step.push(np.ones((1, 2, 2)), lambda *_: None)
    assert window_then_step.next_block_ends_window()


def test_tangent_apply_is_the_call():
    rng = np.random.default_rng(3)
    a = rng.standard_normal((3, 8, 40))
    covs = a @ np.swapaxes(a, -1, -2) / 40
    ref = invsqrtm(covs.mean(axis=0))[None].repeat(3, axis=0)
    tm = TangentMap(3, 8)
    out_call, out_apply = np.zeros(3 * 36), np.zeros((3, 36))
    tm(covs, ref, out_call)
    assert tm.finite and tm.apply(covs, ref, out_apply) is True
    np.testing.assert_array_equal(out_call, out_apply.reshape(-1))
