"""The CUDA path of training and inference (marked ``gpu``: skipped where no CUDA device is at hand,
see ``tests/conftest.py``): a few batches of TEST trained on CUDA through ``train_method``, and a
decision of the shipped TEST policy moved to CUDA against the same decision on the CPU."""

import math

import pytest
import torch

from torchrl_test.data.synthetic import synthetic_trajectories
from torchrl_test.evaluation import make_eval_env
from torchrl_test.methods import load_policy, read_checkpoint, train_method

pytestmark = pytest.mark.gpu

TINY = {"data": {"context_length": 5, "batch_size": 4}, "train": {"num_batches": 3}, "optim": {"warmup_steps": 1},
        "models": {"test": {"embed_dim": 16, "num_layers": 1, "num_heads": 2, "ensemble_size": 2}}}


def test_test_trains_on_cuda_and_its_checkpoint_comes_back_to_the_cpu(tmp_path):
    path = train_method("test", synthetic_trajectories(4, seed=0), tmp_path / "policy.pt", TINY, seed=0,
                        device="cuda", checkpoint_path=tmp_path / "trainer.pt")
    # the trainer's state, written at the end of training, holds the weights as they trained: on CUDA
    trained = torch.load(tmp_path / "trainer.pt", weights_only=True)["trainer"]["loss_module"]
    assert all(v.is_cuda for v in trained.values() if v.is_floating_point())
    ckpt = read_checkpoint(path)
    final = ckpt["train"]["final"]  # the losses of a batch on the trained network, computed on CUDA
    assert final and all(math.isfinite(v) for v in final.values())
    for name, weight in ckpt["state_dict"].items():  # the policy's weights are those, on the CPU
        assert weight.device.type == "cpu" and torch.isfinite(weight).all(), name
        (trained_name,) = [k for k in trained if k.endswith("." + name)]
        assert torch.equal(weight, trained[trained_name].cpu()), name


def test_a_policy_decides_on_cuda_as_on_the_cpu(monkeypatch):
    # TF32 off (cuDNN's convolutions default to it; matmuls do not at "highest"): the two devices
    # then differ by float32 rounding only
    monkeypatch.setattr(torch.backends.cudnn, "allow_tf32", False)
    assert torch.get_float32_matmul_precision() == "highest"
    cpu = load_policy("pretrained:test")
    cuda = load_policy("pretrained:test").to("cuda")
    assert all(p.is_cuda for p in cuda.parameters())
    env = make_eval_env("square_table", transform=cpu.env_transform, seed=0)
    step = env.reset()
    on_cpu, on_cuda = cpu(step.clone()), cuda(step.clone())
    assert on_cuda["action"].device.type == "cpu"  # written back where the env's entries are
    torch.testing.assert_close(on_cuda["action"], on_cpu["action"], atol=1e-4, rtol=1e-4)
    assert torch.equal(on_cuda["skill"], on_cpu["skill"])
    env.close()
    # the CPU env steps the CUDA policy: its copy of the policy's env transform lives on the env's device
    env = make_eval_env("square_table", transform=cuda.env_transform, seed=0)
    rollout = env.rollout(5, cuda)
    env.close()
    assert rollout["action"].device.type == "cpu" and torch.isfinite(rollout["action"]).all()
