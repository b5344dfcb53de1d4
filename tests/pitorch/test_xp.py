"""The backend namespace's products for one learner: a (1, …) stack takes the 2-D product only where it gives the
batched product's numbers to the last bit, so that a single run stays its population's member."""

import pytest
import torch

from pitorch.xp import BMM_NAIVE_BELOW, TORCH, _gemm_sized, affine, matmul

SIZES = (1, 2, 3, 5, 8, 9)
BATCHES = (1, 3, 7, 16, 44, 50, 100, 256, 4096)


@pytest.mark.parametrize("k", SIZES)
@pytest.mark.parametrize("j", SIZES)
def test_a_batched_product_of_one_equals_the_2d_product_where_it_goes_to_gemm(k, j):
    """The premise of :func:`pitorch.xp._gemm_sized`, on this torch: bmm/baddbmm of one batch equal mm/addmm
    exactly from BMM_NAIVE_BELOW multiply-adds on (and differ below it for some shapes: torch's own loops)."""
    g = torch.Generator().manual_seed(k * 10 + j)
    for B in BATCHES:
        x = torch.randn(1, k, B, generator=g, dtype=torch.float64)
        M = torch.randn(1, j, k, generator=g, dtype=torch.float64)
        D = torch.randn(1, j, B, generator=g, dtype=torch.float64)
        if not _gemm_sized(j, k, B):
            continue
        assert torch.equal((M @ x)[0], M[0] @ x[0])
        assert torch.equal(torch.baddbmm(D, M, x, beta=0.9, alpha=0.3)[0],
                           torch.addmm(D[0], M[0], x[0], beta=0.9, alpha=0.3))


def test_below_the_threshold_the_batched_product_may_round_differently():
    """Why the threshold is kept: some small products of one batch round differently from their 2-D product (if
    torch ever made them equal, the threshold could go)."""
    g = torch.Generator().manual_seed(0)
    differ = 0
    for k in SIZES:
        for B in (3, 7, 16, 44):
            x = torch.randn(1, k, B, generator=g, dtype=torch.float64)
            M = torch.randn(1, 2, k, generator=g, dtype=torch.float64)
            D = torch.randn(1, 2, B, generator=g, dtype=torch.float64)
            if 2 * k * B < BMM_NAIVE_BELOW:
                differ += not torch.equal(torch.baddbmm(D, M, x)[0], torch.addmm(D[0], M[0], x[0]))
    assert differ > 0


@pytest.mark.parametrize("B", BATCHES)
@pytest.mark.parametrize("layout", ["batch-last", "row-major"])
def test_affine_of_one_member_equals_its_batched_product_exactly(B, layout):
    g = torch.Generator().manual_seed(B)
    x = torch.randn(1, 3, B, generator=g, dtype=torch.float64).mT
    if layout == "row-major":
        x = x.contiguous()
    M = torch.randn(1, 4, 3, generator=g, dtype=torch.float64)
    add = torch.randn(1, B, 4, generator=g, dtype=torch.float64)
    xt = x.mT.contiguous()
    assert torch.equal(affine(x, M), (M @ xt).mT)
    assert torch.equal(affine(x, M[0]), (M @ xt).mT)
    assert torch.equal(affine(x, M, add), torch.baddbmm(add.mT, M, xt).mT)
    out = affine(x, M, add)
    assert out.shape == (1, B, 4) and out.mT.is_contiguous()     # batch-last, as the batched product's


def test_affine_of_one_member_is_differentiable():
    x = torch.randn(1, 4096, 2, dtype=torch.float64).mT.contiguous().mT
    M = torch.randn(1, 2, 2, dtype=torch.float64, requires_grad=True)
    affine(x, M).sum().backward()
    assert torch.allclose(M.grad, x.sum(1, keepdim=True).expand(1, 2, 2))


@pytest.mark.parametrize("B", BATCHES)
def test_the_torch_backends_addmm_of_one_member_equals_baddbmm(B):
    g = torch.Generator().manual_seed(B)
    xi = torch.randn(1, B, 3, generator=g, dtype=torch.float64)
    D = torch.randn(1, 3, 3, generator=g, dtype=torch.float64)
    got = TORCH.addmm(D, xi.mT, xi, 0.99, 0.01 / B)
    assert got.shape == (1, 3, 3)
    assert torch.equal(got, torch.baddbmm(D, xi.mT, xi, beta=0.99, alpha=0.01 / B))


def _operand(g, rows, cols, transposed):
    x = torch.randn(1, cols, rows, generator=g, dtype=torch.float64).mT if transposed else \
        torch.randn(1, rows, cols, generator=g, dtype=torch.float64)
    return x


@pytest.mark.parametrize("k", SIZES)
@pytest.mark.parametrize("j", SIZES)
@pytest.mark.parametrize("layouts", [(False, False), (True, False), (False, True), (True, True)])
def test_matmul_of_one_member_equals_the_batched_product_exactly(k, j, layouts):
    """Both operands in both layouts, the batch as the columns (M xᵀ) and as the inner dimension (xᵀ y), and the
    1 × 1 result, which a 2-D product computes as a dot product and rounds differently."""
    g = torch.Generator().manual_seed(k * 10 + j)
    for B in BATCHES:
        for rows, inner, cols in ((j, k, B), (j, B, k)):
            a, b = _operand(g, rows, inner, layouts[0]), _operand(g, inner, cols, layouts[1])
            got = matmul(a, b)
            assert got.shape == (1, rows, cols)
            assert torch.equal(got, a @ b), (rows, inner, cols)
