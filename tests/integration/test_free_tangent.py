"""FreeTangent: the free-coordinate tangent assembled into a fixed pattern equals the
assembly's Hessian restricted to the free coordinates, at a loaded state and with and
without tissue."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import exutorso as et
from exutorso.mechanics.assembly import FreeTangent, RxyzAssembly

CASE = Path(__file__).resolve().parents[2] / "cases" / "scoliosis_pads.toml"


def _state(asm, model, rng):
    """A smooth, non-trivial state: small bone motions, a smooth tissue field."""
    q = np.zeros(asm.ndof)
    q[: asm.nbd] = 2e-4 * rng.standard_normal(asm.nbd)
    if model.tissue is not None:
        X = model.tissue.mesh.nodes[model.tissue.free]
        q[asm.nbd :] = (5e-4 * np.sin(5.0 * X[:, [1, 2, 0]])).ravel()
    return q


@pytest.mark.parametrize("tissue", [True, False])
def test_free_tangent_equals_restricted_hessian(tissue, rng):
    case = CASE if tissue else CASE.with_name("bone_pads.toml")
    model = et.build(et.load_case(case, overrides=["tissue.n_tets=2500"]))
    assert (model.tissue is not None) == tissue
    asm = RxyzAssembly(model)
    ft = FreeTangent(asm)
    free = np.setdiff1d(np.arange(asm.ndof), asm.fixed_dofs())
    np.testing.assert_array_equal(ft.free, free)
    q = _state(asm, model, rng)
    for t in (0.0, 0.4, 1.0):
        K_ref = asm.hessian(q, t)[free][:, free].toarray()
        K = ft(q, t)
        assert K.shape == K_ref.shape and K.has_sorted_indices
        scale = np.abs(K_ref).max()
        np.testing.assert_allclose(K.toarray(), K_ref, rtol=0, atol=1e-14 * scale)
    # the same pattern arrays on every call (linear solvers key their analysis on them)
    K2 = ft(q, 1.0)
    assert K2.indices is K.indices and K2.indptr is K.indptr and K2.data is not K.data
    assert np.abs(K2 - K2.T).max() <= 1e-14 * np.abs(K2).max()


def test_element_stiffness_blocks_and_buffer(rng):
    """Blocked evaluation into a caller's buffer equals one whole-array evaluation."""
    from exutorso.mechanics import tissue as tis

    model = et.build(et.load_case(CASE, overrides=["tissue.n_tets=2500"]))
    el = model.tissue.elements
    x = model.tissue.mesh.nodes + 1e-4 * np.sin(7.0 * model.tissue.mesh.nodes)
    ref = el.element_stiffness(x, model.mu, model.lam)
    old = tis.ELEMENT_BLOCK
    try:
        tis.ELEMENT_BLOCK = el.n_tets + 1
        whole = el.element_stiffness(x, model.mu, model.lam)
        tis.ELEMENT_BLOCK = 97
        buf = np.full((el.n_tets, 12, 12), np.nan)
        out = el.element_stiffness(x, model.mu, model.lam, out=buf)
    finally:
        tis.ELEMENT_BLOCK = old
    assert out is buf
    np.testing.assert_array_equal(out, whole)
    np.testing.assert_array_equal(ref, whole)
    with pytest.raises(ValueError, match=r"out must be a float64 array of shape"):
        el.element_stiffness(x, model.mu, model.lam, out=np.empty((3, 12, 12)))


def test_neo_hookean_closed_form_element_stiffness(rng):
    """The Neo-Hookean closed form equals V G C G^T contracted from its tangent, is
    exactly symmetric, and TetElements uses it (same result as the generic path)."""
    from exutorso.mechanics.tissue import TetElements
    from exutorso_plugins.materials.neo_hookean import NeoHookean

    nh = NeoHookean()
    n = 64
    F = np.eye(3) + 0.2 * rng.standard_normal((n, 3, 3))
    F[np.linalg.det(F) <= 0] = np.eye(3)
    G = rng.standard_normal((n, 4, 3))
    V = rng.random(n) + 0.1
    K = nh.element_stiffness(F, G, V, 1.1e4, 4.3e4)
    ref = np.einsum("n,naJ,niJkL,nbL->naibk", V, G, nh.tangent(F, 1.1e4, 4.3e4), G).reshape(n, 12, 12)
    np.testing.assert_allclose(K, ref, rtol=0, atol=1e-13 * np.abs(ref).max())
    np.testing.assert_array_equal(K, np.swapaxes(K, 1, 2))

    class Generic:  # the same material without the closed form
        name, version = nh.name, nh.version

        def tangent(self, F, mu, lam):
            return nh.tangent(F, mu, lam)

    model = et.build(et.load_case(CASE, overrides=["tissue.n_tets=2500"]))
    el = model.tissue.elements
    x = model.tissue.mesh.nodes + 1e-4 * np.sin(7.0 * model.tissue.mesh.nodes)
    generic = TetElements(el.X, el.tets, Generic())
    a = el.element_stiffness(x, model.mu, model.lam)
    b = generic.element_stiffness(x, model.mu, model.lam)
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-12 * np.abs(b).max())
