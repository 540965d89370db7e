"""SE(3) identities: exp/log round trip, adjoint against finite differences, composition and action."""

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from dlrecon.geometry import se3


def _random_xi(n, scale=1.0, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(n, 6, generator=g, dtype=torch.float64) * 2 - 1) * scale


def test_exp_log_round_trip_including_small_and_near_pi_angles():
    xi = _random_xi(200, 1.5)
    tiny = _random_xi(20, 1e-8, seed=1)
    axis = torch.nn.functional.normalize(_random_xi(20, 1.0, seed=2)[:, 3:], dim=-1)
    near_pi = torch.cat([_random_xi(20, 1.0, seed=3)[:, :3], axis * (torch.pi - 1e-4)], -1)
    for batch in (xi, tiny, near_pi):
        torch.testing.assert_close(se3.log(se3.exp(batch)), batch, atol=1e-7, rtol=1e-7)


def test_exp_rotation_matches_scipy_and_is_orthonormal():
    xi = _random_xi(50, 2.0)
    R = se3.exp(xi)[:, :3, :3]
    expected = Rotation.from_rotvec(xi[:, 3:].numpy()).as_matrix()
    np.testing.assert_allclose(R.numpy(), expected, atol=1e-12)
    eye = torch.eye(3, dtype=torch.float64).expand(50, 3, 3)
    torch.testing.assert_close(R @ R.transpose(1, 2), eye)


def test_exp_of_a_pure_translation_and_the_exponential_series():
    xi = torch.tensor([0.3, -0.2, 0.5, 0.0, 0.0, 0.0], dtype=torch.float64)
    T = se3.exp(xi)
    torch.testing.assert_close(T[:3, 3], xi[:3])
    xi = _random_xi(5, 0.8, seed=4)
    for k in range(5):
        X = torch.zeros(4, 4, dtype=torch.float64)
        X[:3, :3] = se3.hat(xi[k, 3:])
        X[:3, 3] = xi[k, :3]
        torch.testing.assert_close(se3.exp(xi[k]), torch.matrix_exp(X))


def test_adjoint_against_finite_differences_and_conjugation():
    T = se3.exp(_random_xi(10, 1.0, seed=5))
    Ad = se3.adjoint(T)
    eps = 1e-6
    for k in range(6):
        e = torch.zeros(10, 6, dtype=torch.float64)
        e[:, k] = eps
        plus = se3.log(T @ se3.exp(e) @ se3.inverse(T))
        minus = se3.log(T @ se3.exp(-e) @ se3.inverse(T))
        torch.testing.assert_close((plus - minus) / (2 * eps), Ad[:, :, k], atol=1e-6, rtol=1e-6)
    xi = _random_xi(10, 0.7, seed=6)  # the identity holds exactly, not only to first order
    torch.testing.assert_close(T @ se3.exp(xi) @ se3.inverse(T), se3.exp((Ad @ xi[:, :, None])[..., 0]))


def test_composition_inverse_and_action():
    A, B, C = (se3.exp(_random_xi(8, 1.0, seed=s)) for s in (7, 8, 9))
    torch.testing.assert_close(se3.compose(se3.compose(A, B), C), se3.compose(A, se3.compose(B, C)))
    eye = torch.eye(4, dtype=torch.float64).expand(8, 4, 4)
    torch.testing.assert_close(se3.compose(A, se3.inverse(A)), eye)
    torch.testing.assert_close(se3.inverse(se3.compose(A, B)), se3.compose(se3.inverse(B), se3.inverse(A)))
    X = torch.randn(8, 5, 3, dtype=torch.float64)
    torch.testing.assert_close(se3.act(se3.compose(A, B), X), se3.act(A, se3.act(B, X)))
    # Adjoint of a product is the product of adjoints.
    torch.testing.assert_close(se3.adjoint(A @ B), se3.adjoint(A) @ se3.adjoint(B))
