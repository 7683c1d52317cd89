import pytest
import torch
from tensordict import TensorDict

from torchrl_maad.modules import InverseDynamicsModel
from torchrl_maad.objectives import InverseDynamicsLoss
from torchrl_maad.trainers import InverseDynamicsTrainer


def transitions(n, value=None):
    s = torch.randn(n, 4) if value is None else torch.full((n, 4), float(value))
    a = torch.randn(n, 2) if value is None else torch.full((n, 2), float(value))
    return TensorDict({"observation": s, "action": a, "next": {"observation": s + a.sum(-1, keepdim=True)}}, [n])


def make_trainer(**kwargs):
    return InverseDynamicsTrainer(InverseDynamicsLoss(InverseDynamicsModel(4, 2)), **kwargs)


def test_patience_rule_stops_after_consecutive_non_improvements():
    # lr=0 and identical rows: every minibatch loss equals the first one, so it never beats the
    # running minimum and the call ends after 1 + patience steps.
    trainer = make_trainer(lr=0.0, patience=7)
    trainer.extend(transitions(100, value=0.5))
    stats = trainer.train()
    assert stats.steps == 8 and stats.converged


def test_hard_cap_on_steps():
    trainer = make_trainer(lr=1e-3, patience=10**6, max_steps=25)
    trainer.extend(transitions(200))
    stats = trainer.train()
    assert stats.steps == 25 and not stats.converged
    assert trainer.train(max_steps=5).steps == 5
    assert trainer.total_steps == 30


def test_min_steps_delays_the_patience_rule():
    trainer = make_trainer(lr=0.0, patience=3, min_steps=20)
    trainer.extend(transitions(50, value=1.0))
    assert trainer.train().steps == 20


def test_buffer_is_fifo_with_capacity():
    trainer = make_trainer(capacity=150)
    first, second = transitions(100), transitions(100)
    trainer.extend(first)
    trainer.extend(second)
    assert len(trainer.buffer) == 150
    stored = trainer.buffer[:]["observation"]
    # The 50 oldest rows of `first` were overwritten by the tail of `second`.
    kept = {tuple(r.tolist()) for r in stored}
    assert all(tuple(r.tolist()) in kept for r in second["observation"])
    assert sum(tuple(r.tolist()) in kept for r in first["observation"]) == 50


def test_extend_accepts_collector_shaped_batches_and_checks_keys():
    trainer = make_trainer()
    trainer.extend(transitions(60).reshape(3, 20))
    assert len(trainer.buffer) == 60
    with pytest.raises(KeyError, match="action"):
        trainer.extend(transitions(10).exclude("action"))


def test_train_on_empty_buffer_is_an_error():
    with pytest.raises(RuntimeError, match="empty"):
        make_trainer().train()


def test_warm_start_keeps_weights_and_optimizer_state():
    trainer = make_trainer(lr=1e-3, patience=10**6, max_steps=10)
    trainer.extend(transitions(200))
    trainer.train()
    weights = [p.detach().clone() for p in trainer.loss_module.parameters()]
    step_before = next(iter(trainer.optimizer.state.values()))["step"].item()
    trainer.train()
    step_after = next(iter(trainer.optimizer.state.values()))["step"].item()
    assert step_after == step_before + 10
    moved = [not torch.equal(w, p) for w, p in zip(weights, trainer.loss_module.parameters())]
    assert any(moved)


def test_heldout_metrics_and_state_dict_roundtrip():
    trainer = make_trainer(lr=1e-3, max_steps=50)
    trainer.extend(transitions(300))
    stats = trainer.train(heldout=transitions(100))
    assert stats.heldout_nll is not None and stats.heldout_r2 is not None
    logged = stats.to_dict()
    assert logged["idm/steps"] == stats.steps and "idm/heldout_r2" in logged

    clone = make_trainer(lr=1e-3, max_steps=50)
    clone.load_state_dict(trainer.state_dict())
    assert len(clone.buffer) == 300
    torch.testing.assert_close(clone.buffer[:]["observation"], trainer.buffer[:]["observation"])
    for a, b in zip(clone.loss_module.parameters(), trainer.loss_module.parameters()):
        torch.testing.assert_close(a, b)
    assert clone.total_steps == trainer.total_steps


def test_seeded_generator_makes_training_reproducible():
    def run():
        torch.manual_seed(0)
        trainer = make_trainer(lr=1e-3, patience=10**6, max_steps=30, generator=torch.Generator().manual_seed(3))
        data = transitions(200)
        trainer.extend(data)
        trainer.train()
        return [p.detach().clone() for p in trainer.loss_module.parameters()]

    for a, b in zip(run(), run()):
        torch.testing.assert_close(a, b)
