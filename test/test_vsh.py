"""Virtual Stack Hallucination: identical patches at corresponding pixels, the blending/splatting formulas,
occlusion handling, the fixed official bugs, value ranges, determinism, and a slow reference (docs/spec/official_code.md
§4)."""
from __future__ import annotations

import numpy as np
import pytest

from levstereo_core.lidar.geometry import HintMap, hint_points
from levstereo_core.fusion import VSHConfig, value_range, vsh
from levstereo_core.fusion.vsh import VSHError
from levstereo_core.fusion.occlusion import visible_hints

C, H, W = 3, 24, 48
PLAIN = VSHConfig(alpha=1.0, splatting=False, mask_occlusions=False)


def _stacks_with_range(lo=-1.0, hi=1.0):
    left = np.zeros((C, H, W), np.float32)
    right = np.zeros((C, H, W), np.float32)
    left[0, 0, 0], right[1, H - 1, W - 1] = lo, hi  # fixes min/max far from the hints
    return left, right


def _hints(*points):
    d = np.zeros((H, W), np.float32)
    for x, y, v in points:
        d[y, x] = v
    return d


def test_identical_patches_at_corresponding_pixels(rng):
    left, right = _stacks_with_range()
    out_l, out_r = vsh(left, right, _hints((20, 10, 6.4)), config=PLAIN, rng=rng)
    for c in range(C):
        patch_l = out_l[c, 9:12, 19:22]
        patch_r = out_r[c, 9:12, 13:16]  # x − round(6.4) = 14
        np.testing.assert_array_equal(patch_l, patch_r)
        assert (patch_l == patch_l[0, 0]).all()  # uniform patch: one value per channel
        assert -1.0 <= patch_l[0, 0] < 1.0
    assert len({float(out_l[c, 10, 20]) for c in range(C)}) == C  # independent values per channel
    # nothing else changed
    changed_l = np.argwhere(out_l != left)
    assert {(int(y), int(x)) for _, y, x in changed_l} <= {(y, x) for y in range(9, 12) for x in range(19, 22)}
    assert not left.any() or left[0, 0, 0] == -1.0  # input not modified
    assert out_l.dtype == np.float32 and out_l.shape == left.shape


def test_non_uniform_patch_values_differ_per_pixel(rng):
    left, right = _stacks_with_range()
    cfg = VSHConfig(alpha=1.0, splatting=False, mask_occlusions=False, uniform_patch=False)
    out_l, out_r = vsh(left, right, _hints((20, 10, 6.0)), config=cfg, rng=rng)
    np.testing.assert_array_equal(out_l[:, 9:12, 19:22], out_r[:, 9:12, 13:16])
    assert len(np.unique(out_l[0, 9:12, 19:22])) == 9


def _values_from_alpha_one(left, right, hints, cfg, seed):
    """The random value written at each hint centre, read back from a run with α = 1 (same draws)."""
    one = VSHConfig(**{**cfg.__dict__, "alpha": 1.0, "splatting": False, "mask_occlusions": False})
    out_l, _ = vsh(left, right, hints, config=one, rng=np.random.default_rng(seed))
    return out_l


def test_blending_formula_without_and_with_splatting(rng):
    left = rng.uniform(-2, 2, (C, H, W)).astype(np.float32)
    right = rng.uniform(-2, 2, (C, H, W)).astype(np.float32)
    hints = _hints((30, 12, 7.25))
    r = _values_from_alpha_one(left, right, hints, VSHConfig(), seed=5)[:, 12, 30].astype(np.float64)
    a = 0.5
    # no splatting: L ← αr + (1−α)L, R[x − round(d)] ← αr + (1−α)R
    cfg = VSHConfig(splatting=False, mask_occlusions=False)
    out_l, out_r = vsh(left, right, hints, config=cfg, rng=np.random.default_rng(5))
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            y, x = 12 + dy, 30 + dx
            np.testing.assert_allclose(out_l[:, y, x], a * r + (1 - a) * left[:, y, x], rtol=1e-6)
            np.testing.assert_allclose(out_r[:, y, x - 7], a * r + (1 - a) * right[:, y, x - 7], rtol=1e-6)
    # splatting, f = 0.25: floor column x − 7 gets R + α(1−f)(r − R), ceil column x − 8 gets R + αf(r − R)
    # (sequential: patch pixel dx writes columns x+dx−7 and x+dx−8, so interior columns get both writes)
    cfg = VSHConfig(mask_occlusions=False)
    out_l, out_r = vsh(left, right, hints, config=cfg, rng=np.random.default_rng(5))
    f = 0.25
    for c in range(C):
        y = 12
        expected = right[c, y].astype(np.float64).copy()
        for dx in (-1, 0, 1):
            c0, c1 = 30 + dx - 7, 30 + dx - 8
            expected[c0] = np.float32((a * r[c] + (1 - a) * expected[c0]) * (1 - f) + expected[c0] * f)
            expected[c1] = np.float32((a * r[c] + (1 - a) * expected[c1]) * f + expected[c1] * (1 - f))
        np.testing.assert_allclose(out_r[c, y], expected, rtol=1e-6)
        np.testing.assert_allclose(out_l[c, y, 29:32], a * r[c] + (1 - a) * left[c, y, 29:32], rtol=1e-6)


def test_occluded_hint_copies_right_content_into_left(rng):
    left = rng.uniform(0, 1, (C, H, W)).astype(np.float32)
    right = rng.uniform(0, 1, (C, H, W)).astype(np.float32)
    # foreground at x = 30 (d = 20 → x_r = 10); background at x = 18 (d = 4 → x_r = 14), close to it → occluded
    hints = _hints((30, 12, 20.0), (18, 12, 4.0))
    xs, ys, ds = hint_points(hints)
    assert visible_hints(xs, ys, ds, H, W).tolist() == [False, True]  # row-major: (18,12) first
    cfg = VSHConfig(splatting=False, patch_size=1)
    out_l, out_r = vsh(left, right, hints, config=cfg, rng=rng)
    # background: right unchanged at its match, left = ½ R[14] + ½ L
    np.testing.assert_allclose(out_l[:, 12, 18], 0.5 * right[:, 12, 14] + 0.5 * left[:, 12, 18], rtol=1e-6)
    assert (out_r[:, 12, 14] == right[:, 12, 14]).all()
    # foreground written in both views
    assert (out_r[:, 12, 10] != right[:, 12, 10]).all()


def test_known_left_side_occlusion_writes_left_only_and_official_bugs_fixed(rng):
    left, right = _stacks_with_range()
    right[:, :, W - 1] = 0.25  # the last column: the official code could write/read it through column −1
    # x = 1, d = 1.6: round → 2, so x − round(d) + dx = −2, −1, 0; floor column 0, ceil column −1
    hints = _hints((1, 10, 1.6))
    out_l, out_r = vsh(left, right, hints, config=VSHConfig(alpha=1.0, splatting=False, mask_occlusions=False),
                       rng=rng)
    v = out_l[0, 10, 1]
    assert (out_l[0, 9:12, 0:3] == v).all()  # all three left columns written (two of them left-only)
    assert (out_r[:, :, W - 1] == 0.25).all()  # fix: no write at column −1 (= W − 1 in numba)
    np.testing.assert_array_equal(out_r[0, 9:12, 0], [v, v, v])  # x − 2 + 2 = 0 is inside
    # occluded + splatting reading the ceil column −1: uses the in-image neighbour only
    hints = _hints((1, 10, 1.6), (4, 10, 3.9))  # second hint: foreground-ish neighbour in the right view
    out_l, out_r = vsh(left, right, hints, config=VSHConfig(), rng=rng)
    assert (out_r[:, :, W - 1] == 0.25).all()
    assert np.isfinite(out_l).all()


def test_value_value_ranges():
    left = np.zeros((2, 8, 8), np.float32)
    right = np.zeros((2, 8, 8), np.float32)
    left[0, :4] = np.linspace(1, 100, 32).reshape(4, 8)
    right[1, 4:] = np.linspace(-50, 10, 32).reshape(4, 8)
    assert value_range(left, right) == (-50.0, 100.0)
    lo, hi = value_range(left, right, VSHConfig(value_range="percentile"))
    nz_l, nz_r = left[left != 0], right[right != 0]
    assert lo == min(np.percentile(nz_l, 5), np.percentile(nz_r, 5))  # bit-identical to numpy
    assert hi == max(np.percentile(nz_l, 95), np.percentile(nz_r, 95))
    # one view empty: the other decides; both empty: min/max of the stacks (no crash)
    assert value_range(left, np.zeros_like(right), VSHConfig(value_range="percentile")) == pytest.approx(
        (np.percentile(nz_l, 5), np.percentile(nz_l, 95)))
    z = np.zeros((2, 8, 8), np.float32)
    assert value_range(z, z, VSHConfig(value_range="percentile")) == (0.0, 0.0)
    out_l, out_r = vsh(z, z, np.full((8, 8), 2.0, np.float32), config=VSHConfig(value_range="percentile"))
    assert not out_l.any() and not out_r.any()
    assert value_range(z, z, VSHConfig(fixed_range=(-1.0, 1.0))) == (-1.0, 1.0)


def test_fast_percentiles_are_bit_identical_to_numpy(rng):
    import sys

    percentiles = sys.modules["levstereo_core.fusion.vsh"]._percentiles
    for n in (1, 2, 3, 10, 1001):
        for qs in ((5.0, 95.0), (0.0, 100.0), (50.0, 50.0), (12.5, 99.9)):
            v = (rng.standard_normal(n) * 10.0 ** rng.integers(-3, 4)).astype(np.float32)
            assert percentiles(v.copy(), qs) == list(np.percentile(v, qs))


def _numpy_nonzero_percentiles(stack, low, high):
    values = stack[stack != 0]
    return None if values.size == 0 else tuple(np.percentile(values, [low, high]).tolist())


def _percentile_inputs(rng):
    """Stacks large enough for the selection path (>= 4 samples' worth of values) and small ones, with the
    edge cases of the percentile rule: all zero, constant, a few non-zero values, ties, signed values with
    both zeros (+0.0 / -0.0), negative only, infinities, and structure the strided sample can miss."""
    big = (4, 256, 320)
    out = []
    for shape in (big, (2, 40, 60), (12, 96, 240)):
        for fraction in (1.0, 0.3, 0.02, 0.0005):
            scale = np.float32(10.0 ** rng.integers(-3, 4))
            a = (rng.standard_normal(shape) * scale).astype(np.float32)
            a[rng.random(shape) >= fraction] = 0
            out.append(a)
    out.append(np.zeros(big, np.float32))  # all zero
    out.append(np.full(big, 2.5, np.float32))  # constant
    ties = np.round(rng.standard_normal(big) * 2).astype(np.float32)
    out.append(ties)  # few distinct values, many ties
    signed = rng.uniform(-1, 1, big).astype(np.float32)
    signed[rng.random(big) < 0.5] = 0
    signed[rng.random(big) < 0.1] = -0.0  # a zero too
    out.append(signed)
    out.append(-np.abs(rng.standard_normal(big)).astype(np.float32))  # negative only
    with_inf = rng.uniform(0, 1, big).astype(np.float32)
    with_inf.reshape(-1)[rng.choice(with_inf.size, 2000, replace=False)] = np.inf
    with_inf.reshape(-1)[rng.choice(with_inf.size, 2000, replace=False)] = -np.inf
    out.append(with_inf)
    few = np.zeros(big, np.float32)
    few.reshape(-1)[rng.choice(few.size, 7, replace=False)] = rng.standard_normal(7).astype(np.float32)
    out.append(few)
    # the values on the sample's stride differ from all others: the sample misplaces the brackets
    tricky = rng.uniform(0, 1, big).astype(np.float32)
    step = max(1, tricky.size // vsh_module._SAMPLE_SIZE)
    tricky.reshape(-1)[::step] = rng.uniform(5, 6, tricky.reshape(-1)[::step].size).astype(np.float32)
    out.append(tricky)
    return out


vsh_module = __import__("sys").modules["levstereo_core.fusion.vsh"]


def test_percentile_range_is_numpys_on_many_inputs(rng):
    """The fast percentile range (selection, issue 14 §7) gives np.percentile's values bit for bit."""
    inputs = _percentile_inputs(rng)
    selected = 0
    for k, a in enumerate(inputs):
        b = inputs[(k + 3) % len(inputs)]
        if b.shape != a.shape:
            b = np.zeros_like(a)
        for low, high in ((5.0, 95.0), (0.0, 100.0), (50.0, 50.0), (1.0, 99.9)):
            ref_a = _numpy_nonzero_percentiles(a, low, high)
            # repr: bit-identical floats, and NaN (−inf … inf interpolated, as numpy does) equals NaN
            assert repr(vsh_module._nonzero_percentiles(a, low, high)) == repr(ref_a), (k, low, high)
            flat = a.reshape(-1)
            assert repr(vsh_module._exact_nonzero_percentiles(flat, low, high)) == repr(ref_a)
            if flat.size >= 4 * vsh_module._SAMPLE_SIZE:
                found = vsh_module._selected_nonzero_percentiles(flat, low, high)
                if found != "exact":
                    selected += 1
                    assert repr(found) == repr(ref_a), (k, low, high)
            cfg = VSHConfig(value_range="percentile", percentile_low=low, percentile_high=high)
            ref_b = _numpy_nonzero_percentiles(b, low, high)
            ranges = [r for r in (ref_a, ref_b) if r is not None]
            expected = ((min(r[0] for r in ranges), max(r[1] for r in ranges)) if ranges else
                        (float(min(a.min(), b.min())), float(max(a.max(), b.max()))))
            assert repr(value_range(a, b, cfg)) == repr(expected)
    assert selected >= 30  # the selection path itself was checked, not only its exact fallback


def test_percentile_selection_decides_the_common_case_and_defers_the_rest(rng):
    voxel_like = np.where(rng.random((12, 96, 320)) < 0.3, rng.standard_normal((12, 96, 320)), 0).astype(np.float32)
    assert vsh_module._selected_nonzero_percentiles(voxel_like.reshape(-1), 5.0, 95.0) != "exact"
    with_nan = voxel_like.copy()
    with_nan[3, 50, 77] = np.nan
    assert vsh_module._selected_nonzero_percentiles(with_nan.reshape(-1), 5.0, 95.0) == "exact"
    sparse = np.zeros((12, 96, 320), np.float32)
    sparse[0, 0, :100] = 1.0  # the sample sees almost nothing: the exact path decides
    assert vsh_module._selected_nonzero_percentiles(sparse.reshape(-1), 5.0, 95.0) == "exact"
    assert vsh_module._nonzero_percentiles(sparse, 5.0, 95.0) == (1.0, 1.0)


def _bracket_pass_reference(flat, low_from, low_to, high_from, high_to):
    nz = flat != 0
    in_low = nz & (flat >= low_from) & (flat <= low_to)
    in_high = nz & (flat >= high_from) & (flat <= high_to)
    counts = (int(nz.sum()), int(np.isnan(flat).sum()), int((flat < low_from).sum()), int((flat < high_from).sum()),
              int(in_low.sum()), int(in_high.sum()))
    return counts, flat[in_low], flat[in_high]


def test_bracket_pass_matches_its_numpy_reference(rng):
    for n in (1, 7, 4095, 4096, 4097, 50_001):
        flat = np.where(rng.random(n) < 0.4, rng.standard_normal(n), 0).astype(np.float32)
        flat[rng.random(n) < 0.01] = np.nan
        for bounds in ((-0.5, -0.1, 0.2, 0.9), (-np.inf, -1.0, 1.0, np.inf), (0.0, 0.0, -3.0, 3.0), (5.0, 6.0, 5.0, 6.0)):
            b = [np.float32(v) for v in bounds]
            ref_counts, ref_low, ref_high = _bracket_pass_reference(flat, *b)
            low_values = np.empty(n + 1, np.float32)
            high_values = np.empty(n + 1, np.float32)
            counts = vsh_module._bracket_pass(flat, *b, low_values, high_values)
            assert tuple(int(c) for c in counts) == ref_counts
            np.testing.assert_array_equal(low_values[:counts[4]], ref_low)  # in the stack's order
            np.testing.assert_array_equal(high_values[:counts[5]], ref_high)
    # a bracket that overflows its buffer still counts every member (the caller then takes the exact path)
    flat = np.ones(10_000, np.float32)
    small = np.empty(16, np.float32)
    counts = vsh_module._bracket_pass(flat, np.float32(1), np.float32(1), np.float32(1), np.float32(1), small, small)
    assert counts[4] == counts[5] == 10_000


def test_lowest_set_byte_matches_a_byte_scan(rng):
    """_lowest_set_byte (the bracket copy's jump to the next membership) against numpy's first non-zero byte."""
    memberships = rng.integers(0, 4, size=(5000, 8)).astype(np.uint8)
    memberships[rng.random(memberships.shape) < 0.7] = 0
    memberships[memberships.sum(axis=1) == 0, rng.integers(0, 8)] = 3
    for row in memberships:
        word = row.view(np.uint64)[0]
        assert vsh_module._lowest_set_byte(word) == int(np.flatnonzero(row)[0])


def test_range_and_sweep_kernels_match_numpy_references(rng):
    """_minmax_keys, _key_float, _gather_nonzero, _prepare_sweep against numpy; _sweep_channels on one channel
    group against the hint-by-hint reference (the other channels untouched)."""
    values = np.concatenate([rng.standard_normal(1000), [0.0, -0.0, np.inf, -np.inf, 1e-40, -1e-40]])
    values = values.astype(np.float32)
    bits = values.view(np.int32)
    dst = np.zeros_like(bits)
    lo, hi = vsh_module._minmax_keys(bits, 3, 900, dst, True)
    assert vsh_module._key_float(lo) == float(values[3:900].min())
    assert vsh_module._key_float(hi) == float(values[3:900].max())
    np.testing.assert_array_equal(dst[3:900], bits[3:900])
    assert not dst[:3].any() and not dst[900:].any()
    lo, hi = vsh_module._minmax_keys(bits, 0, bits.shape[0], dst, False)
    assert (vsh_module._key_float(lo), vsh_module._key_float(hi)) == (-np.inf, np.inf)
    out = np.empty(values.shape[0] + 1, np.float32)
    for step in (1, 3, 7):
        n = vsh_module._gather_nonzero(values, step, out)
        np.testing.assert_array_equal(out[:n], values[::step][values[::step] != 0])
    draws = rng.random((50, 3, 1))
    scaled = draws.copy()
    assert vsh_module._prepare_sweep(vsh_module._NO_KEYS, vsh_module._NO_KEYS, 0, -2.0, 5.0, scaled) == (-2.0, 5.0)
    np.testing.assert_array_equal(scaled, draws * 7.0 + -2.0)  # numpy's u·(S+ − S−) + S−

    c, h, w = 5, 40, 64
    left = rng.uniform(-1, 1, (c, h, w)).astype(np.float32)
    right = rng.uniform(-1, 1, (c, h, w)).astype(np.float32)
    hints = np.where(rng.random((h, w)) < 0.05, rng.uniform(0.3, 30, (h, w)), 0).astype(np.float32)
    cfg = VSHConfig(value_range="minmax", fixed_range=(-1.0, 1.0))
    ref_l, ref_r = _reference_vsh(left, right, hints, cfg, seed=9)
    xs, ys, ds = hint_points(hints)
    occluded = ~visible_hints(xs, ys, ds, h, w)
    draws = np.random.default_rng(9).random((len(xs), c, 1)) * 2.0 + -1.0
    work_l, work_r = left.copy(), right.copy()
    vsh_module._sweep_channels(work_l, work_r, vsh_module.HintList(xs, ys, ds, occluded), draws,
                               vsh_module.Blend(0.5, True, 1), 1, 3)
    np.testing.assert_array_equal(work_l[1:3], ref_l[1:3])
    np.testing.assert_array_equal(work_r[1:3], ref_r[1:3])
    np.testing.assert_array_equal(work_l[[0, 3, 4]], left[[0, 3, 4]])
    np.testing.assert_array_equal(work_r[[0, 3, 4]], right[[0, 3, 4]])


def test_deterministic_and_hintmap_and_2d(rng):
    left = rng.uniform(0, 1, (C, H, W)).astype(np.float32)
    right = rng.uniform(0, 1, (C, H, W)).astype(np.float32)
    hints = np.where(rng.random((H, W)) < 0.1, rng.uniform(1, 20, (H, W)), 0).astype(np.float32)
    a = vsh(left, right, hints, rng=np.random.default_rng(3))
    b = vsh(left, right, HintMap(hints, t_z=0), rng=np.random.default_rng(3))
    c = vsh(left, right, hints, rng=np.random.default_rng(4))
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert not np.array_equal(a[0], c[0])
    l2, r2 = vsh(left[0], right[0], hints, rng=np.random.default_rng(3))
    assert l2.shape == (H, W)
    with pytest.raises(VSHError, match="do not match"):
        vsh(left, right, hints[:, :-1])
    with pytest.raises(VSHError, match="differ"):
        vsh(left, right[:2], hints)


def _reference_vsh(left, right, hints, cfg, seed):
    """Spec §4.3 written out in Python (with the documented fixes), drawing values as the implementation."""
    L, R = left.astype(np.float32).copy(), right.astype(np.float32).copy()
    C, H, W = L.shape  # noqa: N806 (the shapes of this scene)
    lo, hi = value_range(L, R, cfg)
    xs, ys, ds = hint_points(hints)
    occ = ~visible_hints(xs, ys, ds, H, W) if cfg.mask_occlusions else np.zeros(len(xs), bool)
    n = (cfg.patch_size - 1) // 2
    vals = np.random.default_rng(seed).random((len(xs), C, 1 if cfg.uniform_patch else cfg.patch_size ** 2))
    vals = vals * (hi - lo) + lo
    a = cfg.alpha  # arithmetic in float64, stored as float32, as the numba kernels (and the official code) do
    for i, (x, y, dv) in enumerate(zip(xs.tolist(), ys.tolist(), ds.astype(np.float64).tolist())):
        d, d0, d1 = int(np.rint(dv)), int(np.floor(dv)), int(np.ceil(dv))
        f = dv - d0
        for j in range(C):
            for dy in range(-n, n + 1):
                for dx in range(-n, n + 1):
                    ly, lx = y + dy, x + dx
                    if not (0 <= ly < H and 0 <= lx < W):
                        continue
                    r = vals[i, j, 0 if cfg.uniform_patch else (dy + n) * cfg.patch_size + dx + n]
                    c0, c1, cr = x - d0 + dx, x - d1 + dx, x - d + dx
                    main = c0 if cfg.splatting else cr
                    if not 0 <= main < W:
                        L[j, ly, lx] = r * a + float(L[j, ly, lx]) * (1 - a)
                    elif not occ[i]:
                        L[j, ly, lx] = r * a + float(L[j, ly, lx]) * (1 - a)
                        if cfg.splatting:
                            o = float(R[j, ly, c0])
                            R[j, ly, c0] = (r * a + o * (1 - a)) * (1 - f) + o * f
                            if 0 <= c1 < W:
                                o = float(R[j, ly, c1])
                                R[j, ly, c1] = (r * a + o * (1 - a)) * f + o * (1 - f)
                        else:
                            R[j, ly, cr] = r * a + float(R[j, ly, cr]) * (1 - a)
                    else:
                        if cfg.splatting:
                            r0 = float(R[j, ly, c0])
                            r1 = float(R[j, ly, c1]) if 0 <= c1 < W else r0
                            m = r0 * (1 - f) + r1 * f
                        else:
                            m = float(R[j, ly, cr])
                        L[j, ly, lx] = m * a + float(L[j, ly, lx]) * (1 - a)
    return L, R


@pytest.mark.parametrize("cfg", [VSHConfig(), VSHConfig(splatting=False), VSHConfig(uniform_patch=False),
                                 VSHConfig(mask_occlusions=False, alpha=0.3), VSHConfig(patch_size=5)])
def test_matches_reference_on_random_scenes(rng, cfg):
    left = rng.uniform(-1, 1, (C, H, W)).astype(np.float32)
    right = rng.uniform(-1, 1, (C, H, W)).astype(np.float32)
    hints = np.where(rng.random((H, W)) < 0.15, rng.uniform(0.3, 30, (H, W)), 0).astype(np.float32)
    ref_l, ref_r = _reference_vsh(left, right, hints, cfg, seed=11)
    out_l, out_r = vsh(left, right, hints, config=cfg, rng=np.random.default_rng(11))
    np.testing.assert_array_equal(out_l, ref_l)
    np.testing.assert_array_equal(out_r, ref_r)


def test_inplace_and_outputs_are_independent(rng):
    big_l = rng.uniform(0, 1, (4, 240, 320)).astype(np.float32)  # > 1 MiB: pooled outputs
    big_r = rng.uniform(0, 1, (4, 240, 320)).astype(np.float32)
    hints = np.where(rng.random((240, 320)) < 0.01, rng.uniform(1, 20, (240, 320)), 0).astype(np.float32)
    a_l, a_r = vsh(big_l, big_r, hints, rng=np.random.default_rng(1))
    keep = a_l.copy()
    b_l, b_r = vsh(big_r, big_l, hints, rng=np.random.default_rng(2))
    np.testing.assert_array_equal(a_l, keep)
    assert not np.shares_memory(a_l, b_l) and not np.shares_memory(a_r, b_r)
    w_l, w_r = big_l.copy(), big_r.copy()
    i_l, i_r = vsh(w_l, w_r, hints, rng=np.random.default_rng(1), inplace=True)
    assert i_l is w_l and i_r is w_r
    np.testing.assert_array_equal(i_l, a_l)
    np.testing.assert_array_equal(i_r, a_r)


def test_larger_scene_with_several_range_units_matches_the_reference(rng):
    """A 4×128×160 scene: both stacks split into several units of the min/max pass, and interior hints of both
    kinds (visible and occluded, fractional disparity) that take the unrolled 3×3 path of the sweep."""
    c, h, w = 4, 128, 160
    left = rng.uniform(-2, 3, (c, h, w)).astype(np.float32)
    right = rng.uniform(-3, 2, (c, h, w)).astype(np.float32)
    hints = np.where(rng.random((h, w)) < 0.02, rng.uniform(0.3, 40, (h, w)), 0).astype(np.float32)
    hints[0, 7], hints[h - 1, w - 1], hints[60, 1] = 3.5, 12.25, 0.75  # borders: the general path
    xs, ys, ds = hint_points(hints)
    occ = ~visible_hints(xs, ys, ds, h, w)
    d0 = np.floor(ds)
    unrolled = (np.ceil(ds) == d0 + 1) & (ys >= 1) & (ys <= h - 2) & (xs >= 1) & (xs <= w - 2) & (xs - 2 - d0 >= 0)
    assert (unrolled & occ).sum() > 5 and (unrolled & ~occ).sum() > 50 and (~unrolled).sum() > 5
    for cfg in (VSHConfig(), VSHConfig(uniform_patch=False, splatting=False)):
        ref_l, ref_r = _reference_vsh(left, right, hints, cfg, seed=5)
        out_l, out_r = vsh(left, right, hints, config=cfg, rng=np.random.default_rng(5))
        np.testing.assert_array_equal(out_l, ref_l)
        np.testing.assert_array_equal(out_r, ref_r)
        w_l, w_r = left.copy(), right.copy()
        vsh(w_l, w_r, hints, config=cfg, rng=np.random.default_rng(5), inplace=True)
        np.testing.assert_array_equal(w_l, ref_l)
        np.testing.assert_array_equal(w_r, ref_r)


def test_inplace_refuses_stacks_that_share_memory(rng):
    both = rng.uniform(0, 1, (C, H, W)).astype(np.float32)
    hints = _hints((20, 10, 4.5))
    with pytest.raises(VSHError, match="share memory"):
        vsh(both, both, hints, inplace=True)
    pair = rng.uniform(0, 1, (2, C, H, W)).astype(np.float32)  # two halves of one array are fine
    out_l, out_r = vsh(pair[0], pair[1], hints, inplace=True)
    assert out_l.base is pair and out_r.base is pair
