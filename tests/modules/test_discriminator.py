import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torch.nn.utils import parametrize

from torchrl_maad.modules.discriminator import Discriminator, DiscriminatorNet
from torchrl_maad.modules.normalizer import RunningObservationNorm

OBS, ACT = 5, 2


def transitions(*batch):
    return TensorDict(
        {
            "observation": torch.randn(*batch, OBS),
            "action": torch.randn(*batch, ACT),
            ("next", "observation"): torch.randn(*batch, OBS),
        },
        list(batch),
    )


def linears(disc):
    return [m for m in disc.module.mlp if isinstance(m, nn.Linear)]


def test_is_tensordict_module_over_s_next_s_by_default():
    disc = Discriminator(OBS, num_cells=(16, 16))
    assert isinstance(disc, TensorDictModule)
    assert disc.in_keys == ["observation", ("next", "observation")]
    assert disc.out_keys == ["d_logits"]
    assert disc(transitions(7))["d_logits"].shape == (7, 1)
    assert disc(transitions(3, 4))["d_logits"].shape == (3, 4, 1)


def test_concatenates_in_key_order_and_returns_the_head_output():
    disc = Discriminator([OBS, ACT], in_keys=["observation", "action"], out_key="logit")
    td = transitions(4)
    expected = disc.module.mlp(torch.cat([td["observation"], td["action"]], -1))
    torch.testing.assert_close(disc(td)["logit"], expected)


def test_spectral_norm_on_hidden_layers_by_default():
    disc = Discriminator(OBS, num_cells=(16, 8))
    *hidden, head = linears(disc)
    assert len(hidden) == 2
    assert all(parametrize.is_parametrized(m, "weight") for m in hidden)
    assert not parametrize.is_parametrized(head)
    assert all(hasattr(m.parametrizations.weight, "original") for m in hidden)


def test_spectral_norm_off_when_asked():
    disc = Discriminator(OBS, num_cells=(16, 8), spectral_norm=False)
    assert not any(parametrize.is_parametrized(m) for m in linears(disc))


def test_spectral_norm_bounds_the_hidden_weights():
    disc = Discriminator(OBS, num_cells=(32, 32))
    with torch.no_grad():
        for m in linears(disc)[:-1]:
            m.parametrizations.weight.original.mul_(7.0)
        for _ in range(30):  # power iterations run in training mode
            disc(transitions(2))
    for m in linears(disc)[:-1]:
        assert float(torch.linalg.matrix_norm(m.weight.detach(), ord=2)) == pytest.approx(1.0, rel=1e-3)


def test_leaky_relu_slope_and_orthogonal_init():
    disc = Discriminator(OBS, num_cells=(16, 16), spectral_norm=False)
    acts = [m for m in disc.module.mlp if isinstance(m, nn.LeakyReLU)]
    assert len(acts) == 2 and all(a.negative_slope == 0.1 for a in acts)
    for m in linears(disc):
        w = m.weight
        gram = w.T @ w if w.shape[0] >= w.shape[1] else w @ w.T
        torch.testing.assert_close(gram, torch.eye(gram.shape[0]), atol=1e-5, rtol=0)
        assert (m.bias == 0).all()


def test_custom_activation():
    disc = Discriminator(OBS, num_cells=(8,), activation_class=nn.Tanh)
    assert isinstance(disc.module.mlp[1], nn.Tanh)


def test_normalizer_is_applied_to_states_only_for_gail_bc():
    norm = RunningObservationNorm(OBS)
    norm.update(torch.randn(500, OBS) * 3 + 1)
    disc = Discriminator([OBS, ACT], in_keys=["observation", "action"], normalizer=norm)
    assert disc.module.normalize == [True, False]
    td = transitions(6)
    expected = disc.module.mlp(torch.cat([norm(td["observation"]), td["action"]], -1))
    torch.testing.assert_close(disc(td)["d_logits"], expected)


def test_normalizer_is_shared_live_and_not_registered():
    norm = RunningObservationNorm(OBS)
    disc = Discriminator(OBS, normalizer=norm, spectral_norm=False)
    assert disc.normalizer is norm
    assert not any("mean" in k or "m2" in k for k in disc.state_dict())
    td = transitions(4)
    before = disc(td)["d_logits"].clone()
    norm.update(torch.randn(100, OBS) * 5 + 3)
    assert not torch.allclose(disc(td)["d_logits"], before)
    td_norm = td.clone()
    td_norm["observation"] = norm(td["observation"])
    td_norm["next", "observation"] = norm(td["next", "observation"])
    plain = Discriminator(OBS, spectral_norm=False)
    plain.load_state_dict(disc.state_dict())
    torch.testing.assert_close(disc(td)["d_logits"], plain(td_norm)["d_logits"])


def test_explicit_normalize_keys():
    norm = RunningObservationNorm(OBS)
    disc = Discriminator(OBS, normalizer=norm, normalize_keys=[("next", "observation")])
    assert disc.module.normalize == [False, True]
    with pytest.raises(ValueError, match="normalize_keys"):
        Discriminator(OBS, normalizer=norm, normalize_keys=["action"])


def test_normalizer_shape_mismatch_raises():
    with pytest.raises(ValueError, match="normaliser"):
        Discriminator([OBS, ACT], in_keys=["observation", "action"], normalizer=RunningObservationNorm(ACT))
    with pytest.raises(ValueError, match="feature sizes"):
        Discriminator([OBS, ACT, 1])


def test_double_inputs_are_cast():
    disc = Discriminator(OBS)
    out = disc(transitions(3).double())["d_logits"]
    assert out.dtype == torch.float32


def test_net_checks_number_of_inputs():
    net = DiscriminatorNet([OBS, OBS])
    with pytest.raises(ValueError, match="expected 2 inputs"):
        net(torch.randn(2, OBS))
