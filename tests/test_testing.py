"""The toy flow generator's field has the Jacobian its docstring claims, so Stage 2 tests on it are analytic."""

from __future__ import annotations

import numpy as np
import pytest

from flowguard.instability import DirectionalSensitivity
from flowguard.kinematic import KinematicScreen
from flowguard.testing import ToyFlowGenerator


@pytest.mark.parametrize("k", [0.0, 2.0])
def test_stage2_on_the_toy_field_matches_its_closed_form_jacobian(k):
    gen = ToyFlowGenerator(KinematicScreen.for_g1().spec, embedding_dim=8, instability=k)
    rng = np.random.default_rng(3)
    z = rng.standard_normal((1, gen.latent_dim))
    cond = gen.target(rng.standard_normal(8))[None]
    probes = rng.standard_normal((16, gen.latent_dim))
    probes /= np.linalg.norm(probes, axis=1, keepdims=True)
    J = gen.exact_jacobian(z[0])
    g_exact = np.einsum("mi,ij,mj->m", probes, J, probes)
    res = DirectionalSensitivity(gen.velocity, method="central-diff")(z, 0.0, cond, probes=probes)
    np.testing.assert_allclose(res.g[0], g_exact, atol=1e-6)
    assert res.R[0] == pytest.approx(g_exact.std(), abs=1e-6)
    if k == 0.0:
        assert res.R[0] < 1e-6  # J = -I: every direction contracts alike
