"""The cached Koopman powers used in inference equal the step-by-step advance used in training,
and the cache follows K when K changes."""
import torch

from predict.gkae import GKAE, GkaeConfig


def test_cached_powers_match_iterated_advance_and_follow_k():
    torch.manual_seed(0)
    m = GKAE(GkaeConfig(latent=16, koopman_hidden=32, graph_hidden=8))
    z = torch.randn(7, 16)
    iterated = m.advance(z, 100)  # grad enabled: the training path
    with torch.no_grad():
        cached = m.advance(z, 100)
        assert cached.shape == (7, 101, 16)
        torch.testing.assert_close(cached, iterated, rtol=1e-4, atol=1e-4)
        m.K.mul_(0.5)  # an optimiser step changes K in place
        after = m.advance(z, 100)
    torch.testing.assert_close(after, m.advance(z, 100).detach(), rtol=1e-4, atol=1e-4)
    assert not torch.allclose(after, cached)
