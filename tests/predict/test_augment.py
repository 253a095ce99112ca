"""Rotation augmentation is exact: rotating the world about z rotates the normalised features."""
import numpy as np
import torch

from predict.features import Normaliser, node_features, rotate_xy


def _rot(a, th):
    out = a.copy()
    c, s = np.cos(th), np.sin(th)
    out[..., 0] = c * a[..., 0] - s * a[..., 1]
    out[..., 1] = s * a[..., 0] + c * a[..., 1]
    return out


def test_rotation_commutes_with_isotropic_features(test_set3):
    es = test_set3
    th = 0.7
    for d, vel in ((3, True), (2, True), (3, False)):
        f = node_features(es.hist_p, es.hist_v, d, 8, vel, centroid=True)
        norm = Normaliser.fit(f, np.ones((2, 4, 3, d)), isotropic_dims=d)
        fr = node_features(_rot(es.hist_p, th), _rot(es.hist_v, th), d, 8, vel, centroid=True)
        x = torch.from_numpy(norm.norm(f))
        c, s = torch.full((x.shape[0], 1), np.cos(th)), torch.full((x.shape[0], 1), np.sin(th))
        torch.testing.assert_close(rotate_xy(x, c, s, d), torch.from_numpy(norm.norm(fr)), atol=1e-4, rtol=1e-4)


def test_centroid_features_ignore_a_horizontal_shift(test_set3):
    es = test_set3
    shift = np.array([123.0, -45.0, 0.0])
    a = node_features(es.hist_p, es.hist_v, 3, 8, True, centroid=True)
    b = node_features(es.hist_p + shift, es.hist_v, 3, 8, True, centroid=True)
    np.testing.assert_allclose(a, b, atol=1e-3)
