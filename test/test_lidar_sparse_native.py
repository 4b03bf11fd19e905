"""The C sparse-conv kernels (real pairs only) against the gather-GEMM-scatter reference."""
import pytest
import torch

from scafusion_core.models import sparse_native
from scafusion_core.models.sparse_conv_cpu import apply_table, build_table
from scafusion_core.testing.sparse_reference import sparse_conv3d_reference

pytestmark = pytest.mark.skipif(not sparse_native.available(),
                                reason=f'C kernels unavailable: {sparse_native.load_error()}')

CASES = [
    (True, (3, 3, 3), (1, 1, 1), (1, 1, 1)),     # SubM 3x3x3
    (False, (3, 3, 3), (2, 2, 2), (1, 1, 1)),    # strided encoder conv
    (False, (3, 3, 3), (2, 2, 2), (1, 1, 0)),    # stage-3 padding [1, 1, 0]
    (False, (1, 1, 3), (1, 1, 2), (0, 0, 0)),    # conv_out
    (False, (3, 3, 3), (1, 1, 1), (0, 0, 0)),    # stride 1, no padding
    (False, (3, 3, 3), (3, 3, 3), (1, 1, 1)),    # stride 3 (generic division path)
    (True, (3, 1, 5), (1, 1, 1), (1, 0, 2)),     # SubM, anisotropic odd kernel (symmetric)
    (True, (2, 3, 3), (1, 1, 1), (1, 1, 1)),     # SubM, even kernel (plain lookups)
]
# every output width path: 8 row-major; 16, 32, 64, 128 offset-major (96 = tile + half
# tile) and generic ones (5, 7, 24); 56 and 40 = full + half + quarter tile of the 8-wide
# paths (AVX2, NEON), with C_in 13 and 6 for the weight gradient's 6-row tiles and remainder
WIDTHS = [(5, 8), (8, 16), (16, 16), (16, 32), (32, 64), (64, 64), (64, 128), (13, 7), (32, 96),
          (8, 5), (24, 24), (13, 56), (6, 40)]


def _coords(n, shape, seed, batches=2):
    g = torch.Generator().manual_seed(seed)
    c = torch.stack([torch.randint(0, batches, (n,), generator=g)]
                    + [torch.randint(0, s, (n,), generator=g) for s in shape], 1)
    return torch.unique(c, dim=0).int()


def _rel(a, b):
    return float((a.double() - b).abs().max() / b.abs().max().clamp_min(1e-30))


@pytest.mark.parametrize('subm,ks,stride,pad', CASES)
def test_native_table_equals_vectorised_table(subm, ks, stride, pad):
    shape = (24, 20, 11)
    coords = _coords(1500, shape, 3)
    fast = build_table(coords, shape, ks, stride, pad, subm)
    slow = build_table(coords, shape, ks, stride, pad, subm, native=False)
    assert torch.equal(fast.out_coords, slow.out_coords)
    assert torch.equal(fast.table, slow.table)
    # the compacted pairs are exactly the table's real entries, in row and offset order
    row_ptr, pairs = fast.pairs()
    valid = fast.table < fast.n_in
    assert torch.equal(row_ptr[1:] - row_ptr[:-1], valid.sum(1))
    nz = valid.nonzero()
    assert torch.equal(pairs[:, 0].long(), nz[:, 1])
    assert torch.equal(pairs[:, 1].long(), fast.table[valid])


def _tall_columns(shape, seed, n_cols=40):
    """Sites filling whole columns (more than rule_rows' short-column scan takes), in order."""
    g = torch.Generator().manual_seed(seed)
    xy = torch.stack([torch.randint(0, 2, (n_cols,), generator=g)]
                     + [torch.randint(0, s, (n_cols,), generator=g) for s in shape[:2]], 1)
    c = torch.cat([xy.repeat_interleave(shape[2], 0),
                   torch.arange(shape[2]).repeat(n_cols)[:, None]], 1)
    return torch.unique(c[torch.rand(len(c), generator=g) < 0.9], dim=0).int()


@pytest.mark.parametrize('layout', ['sorted', 'shuffled', 'tall', 'tall-shuffled',
                                    'tall-z-descending'])
@pytest.mark.parametrize('subm,ks,stride,pad', CASES + [
    (False, (1, 1, 1), (3, 3, 3), (0, 0, 0)),    # sites past the strided mask's range table
    (False, (2, 2, 2), (3, 2, 3), (0, 0, 0))])
def test_native_rulebook_paths_equal_the_vectorised_table(layout, subm, ks, stride, pad):
    """Sites in linear-key order (the column index's sorted path), shuffled or by column with
    d2 descending (its counting sort), columns short (rule_rows' branch-free scan) or tall (its
    per-column loop), one and two threads: the vectorised table's rulebook every time."""
    shape = (24, 20, 11) if layout in ('sorted', 'shuffled') else (9, 8, 40)
    coords = _coords(1500, shape, 5) if shape[2] == 11 else _tall_columns(shape, 6)
    if layout.endswith('shuffled'):
        coords = coords[torch.randperm(len(coords), generator=torch.Generator().manual_seed(7))]
    if layout.endswith('z-descending'):
        c = coords.long()
        coords = coords[torch.argsort(((c[:, 0] * shape[0] + c[:, 1]) * shape[1] + c[:, 2])
                                      * shape[2] - c[:, 3])]
    slow = build_table(coords, shape, ks, stride, pad, subm, native=False)
    threads = torch.get_num_threads()
    try:
        for t in (1, 2):
            torch.set_num_threads(t)
            fast = build_table(coords, shape, ks, stride, pad, subm)
            assert torch.equal(fast.out_coords, slow.out_coords)
            assert torch.equal(fast.table, slow.table)
    finally:
        torch.set_num_threads(threads)


@pytest.mark.parametrize('subm,ks,stride,pad', CASES)
@pytest.mark.parametrize('c_in,c_out', WIDTHS)
def test_native_conv_matches_reference_forward_and_backward(subm, ks, stride, pad, c_in, c_out):
    shape = (24, 20, 11)
    coords = _coords(1500, shape, 5)
    g = torch.Generator().manual_seed(6)
    feats = torch.randn(len(coords), c_in, dtype=torch.float64, generator=g, requires_grad=True)
    weight = torch.randn(c_out, *ks, c_in, dtype=torch.float64, generator=g, requires_grad=True)
    ref, ref_coords = sparse_conv3d_reference(feats, coords, shape, weight, stride, pad, subm)
    rules = build_table(coords, shape, ks, stride, pad, subm)
    f32 = feats.detach().float().requires_grad_()
    w32 = weight.detach().float().requires_grad_()
    out = apply_table(f32, w32, rules)
    assert out.dtype == torch.float32
    assert torch.equal(ref_coords, rules.out_coords)
    assert _rel(out, ref) < 1e-5
    up = torch.randn(ref.shape, dtype=torch.float64, generator=g)
    g_ref = torch.autograd.grad((ref * up).sum(), [feats, weight])
    g_out = torch.autograd.grad((out * up.float()).sum(), [f32, w32])
    for a, b in zip(g_out, g_ref):
        assert a.shape == b.shape
        assert _rel(a, b) < 1e-5


def test_native_is_deterministic_and_thread_count_independent():
    shape = (40, 40, 9)
    coords = _coords(6000, shape, 7, batches=1)
    rules = build_table(coords, shape, (3, 3, 3), subm=True)
    feats = torch.randn(len(coords), 16, requires_grad=True)
    weight = torch.randn(32, 3, 3, 3, 16, requires_grad=True)
    up = torch.randn(len(coords), 32)

    def run():
        out = apply_table(feats, weight, rules)
        return (out.detach(), *torch.autograd.grad((out * up).sum(), [feats, weight]))
    old = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = run()
        torch.set_num_threads(2)
        two = run()
    finally:
        torch.set_num_threads(old)
    # rows are summed by one thread each and the weight gradient in fixed chunks: same bits
    for a, b, c in zip(one, two, run()):
        assert torch.equal(a, b) and torch.equal(b, c)


def test_native_handles_empty_input_and_isolated_sites():
    empty = torch.zeros((0, 4), dtype=torch.int32)
    for subm, stride in ((True, 1), (False, 2)):
        rules = build_table(empty, (8, 8, 8), (3, 3, 3), (stride,) * 3, (1, 1, 1), subm)
        assert rules.table.shape == (0, 27)
        out = apply_table(torch.zeros((0, 4)), torch.randn(8, 3, 3, 3, 4), rules)
        assert out.shape == (0, 8)
    coords = torch.tensor([[0, 0, 0, 0], [0, 5, 5, 5]], dtype=torch.int32)
    rules = build_table(coords, (8, 8, 8), (3, 3, 3), subm=True)
    feats = torch.randn(2, 4)
    weight = torch.randn(8, 3, 3, 3, 4)
    out = apply_table(feats, weight, rules)
    # isolated sites see only the centre tap
    torch.testing.assert_close(out, feats @ weight[:, 1, 1, 1, :].t())


def test_feature_rows_must_match_the_rulebook():
    coords = _coords(50, (6, 6, 6), 1)
    rules = build_table(coords, (6, 6, 6), (3, 3, 3), subm=True)
    with pytest.raises(ValueError, match='feature rows'):
        apply_table(torch.randn(len(coords) + 1, 4), torch.randn(4, 3, 3, 3, 4), rules)


def test_encoder_native_equals_torch_table_path():
    from scafusion_core.models.lidar_encoder import SparseEncoder, SparseEncoderConfig
    torch.manual_seed(0)
    cfg = SparseEncoderConfig(in_channels=5, voxel_size=(0.4, 0.4, 0.2),
                              point_cloud_range=(-6.4, -6.4, -5.0, 6.4, 6.4, 3.0),
                              base_channels=8, output_channels=16,
                              encoder_channels=((8, 16), (16, 32), (32, 64), (64,)),
                              encoder_paddings=((0, 1), (0, 1), (0, (1, 1, 0)), (0,)))
    enc = SparseEncoder(cfg).eval()
    x, y, z = cfg.get_sparse_shape()
    coords = _coords(900, (x, y, z), 11)
    feats = torch.randn(len(coords), 5)
    with torch.no_grad():
        fast = enc(feats, coords, 2)
        enc.set_cpu_backend('torch')
        slow = enc(feats, coords, 2)
    assert _rel(fast, slow.double()) < 1e-5
    with pytest.raises(ValueError, match='cpu_backend'):
        enc.set_cpu_backend('cuda')


def test_strided_sites_on_a_grid_taller_than_64():
    """The output-site bitmask spans several 64-bit words per column."""
    shape = (9, 7, 150)
    coords = _coords(800, shape, 21)
    for ks, stride, pad in (((3, 3, 3), (2, 2, 2), (1, 1, 1)), ((1, 1, 3), (1, 1, 2), (0, 0, 0))):
        fast = build_table(coords, shape, ks, stride, pad)
        slow = build_table(coords, shape, ks, stride, pad, native=False)
        assert torch.equal(fast.out_coords, slow.out_coords)
        assert torch.equal(fast.table, slow.table)


def test_transposed_pairs_equal_the_inverse_table():
    coords = _coords(1500, (24, 20, 11), 8)
    for subm, stride in ((True, 1), (False, 2)):
        rules = build_table(coords, (24, 20, 11), (3, 3, 3), (stride,) * 3, (1, 1, 1), subm)
        inv_ptr, inv = rules.inverse_pairs()
        table = rules.inverse()
        valid = table < rules.table.shape[0]
        assert torch.equal(inv_ptr[1:] - inv_ptr[:-1], valid.sum(1))
        assert torch.equal(inv[:, 0].long(), valid.nonzero()[:, 1])
        assert torch.equal(inv[:, 1].long(), table[valid])


def test_pthreads_build_gives_the_same_bits(monkeypatch):
    """The fallback build (no OpenMP) computes exactly what the OpenMP build does."""
    try:
        other = sparse_native.open_library(
            sparse_native.build(openmp=not sparse_native.uses_openmp()))
    except (RuntimeError, OSError) as exc:
        pytest.skip(f'the other build is unavailable here: {exc}')
    assert bool(other.scaf_uses_openmp()) != sparse_native.uses_openmp()
    coords = _coords(1500, (24, 20, 11), 9)
    g = torch.Generator().manual_seed(10)
    feats = torch.randn(len(coords), 16, generator=g)
    weight = torch.randn(32, 3, 3, 3, 16, generator=g)

    def run():
        outs = []
        for subm, stride in ((True, 1), (False, 2)):
            rules = build_table(coords, (24, 20, 11), (3, 3, 3), (stride,) * 3, (1, 1, 1),
                                subm)
            f = feats.clone().requires_grad_()
            w = weight.clone().requires_grad_()
            out = apply_table(f, w, rules)
            out.square().sum().backward()
            outs += [rules.out_coords, rules.table, out.detach(), f.grad, w.grad]
        return outs
    ref = run()
    monkeypatch.setattr(sparse_native, 'load', lambda: other)
    for a, b in zip(ref, run()):
        assert torch.equal(a, b)


@pytest.mark.parametrize('c_out', [16, 64])        # row-major and offset-major kernels
def test_fused_epilogue_equals_torch_epilogue(c_out):
    from scafusion_core.models.sparse_conv_cpu import epilogue
    coords = _coords(1500, (24, 20, 11), 12)
    rules = build_table(coords, (24, 20, 11), (3, 3, 3), subm=True)
    g = torch.Generator().manual_seed(13)
    feats = torch.randn(len(coords), 32, generator=g)
    weight = torch.randn(c_out, 3, 3, 3, 32, generator=g)
    bias = torch.randn(c_out, generator=g)
    residual = torch.randn(len(coords), c_out, generator=g)
    with torch.no_grad():
        fused = apply_table(feats, weight, rules, bias=bias, residual=residual, relu=True)
        plain = epilogue(apply_table(feats, weight, rules), bias, residual, True)
    assert (fused == 0).any() and (fused > 0).any()
    torch.testing.assert_close(fused, plain, rtol=1e-6, atol=1e-5)


def test_avx2_register_tiles_give_the_previous_bits(monkeypatch):
    """The AVX2 forward's tiles (weights held in registers, half tiles where C_in < C_out)
    sum every output in the order the previous tiling did: the same bits at every width.

    The previous tiling is the same source built with -DSCAF_AVX2_KM_NO_PIN
    -DSCAF_AVX2_KM_ALWAYS_FULL (no-ops off the AVX2 path, where the test still holds).
    """
    try:
        other = sparse_native.open_library(sparse_native.build(
            openmp=sparse_native.uses_openmp(),
            extra_flags=('-DSCAF_AVX2_KM_NO_PIN', '-DSCAF_AVX2_KM_ALWAYS_FULL')))
    except (RuntimeError, OSError) as exc:
        pytest.skip(f'the other build is unavailable here: {exc}')
    coords = _coords(1500, (24, 20, 11), 14)
    g = torch.Generator().manual_seed(15)

    def run(rules, feats, weight, bias, residual):
        with torch.no_grad():
            return apply_table(feats, weight, rules, bias=bias, residual=residual, relu=True)
    for subm, stride in ((True, 1), (False, 2)):
        rules = build_table(coords, (24, 20, 11), (3, 3, 3), (stride,) * 3, (1, 1, 1), subm)
        m = rules.out_coords.shape[0]
        for c_in, c_out in WIDTHS + [(128, 128), (64, 32)]:
            feats = torch.randn(len(coords), c_in, generator=g)
            weight = torch.randn(c_out, 3, 3, 3, c_in, generator=g)
            bias = torch.randn(c_out, generator=g)
            residual = torch.randn(m, c_out, generator=g) if subm else None
            with monkeypatch.context() as mp:
                mp.setattr(sparse_native, 'load', lambda: other)
                ref = run(rules, feats, weight, bias, residual)
            assert torch.equal(run(rules, feats, weight, bias, residual), ref), (c_in, c_out)
