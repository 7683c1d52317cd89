import torch
from tensordict import TensorDict, TensorDictBase

from torchrl_maad import speedups


def test_enable_keeps_from_any_semantics_and_disable_restores_it():
    was_enabled = speedups._original_from_any is not None  # recipe tests may have enabled it
    speedups.disable()
    original = TensorDictBase.__dict__["from_any"].__func__
    x = torch.randn(3)
    try:
        speedups.enable()
        speedups.enable()  # idempotent
        assert TensorDictBase.__dict__["from_any"].__func__ is not original
        assert TensorDict.from_any(x) is x
        td = TensorDict.from_any({"a": torch.zeros(2, 3)}, auto_batch_size=True)
        assert isinstance(td, TensorDictBase) and td.batch_size == (2, 3)
        nested = TensorDict.from_any({"b": {"c": torch.ones(1)}})
        assert torch.equal(nested["b", "c"], torch.ones(1))
    finally:
        speedups.disable()
    assert TensorDictBase.__dict__["from_any"].__func__ is original
    assert TensorDict.from_any(x) is x
    if was_enabled:
        speedups.enable()
