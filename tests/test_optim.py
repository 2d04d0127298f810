"""common.optim gives torch.optim's numbers without importing torch._dynamo, and reads its checkpoints."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch

from common.optim import Adam, LambdaSchedule


def _nets(seed: int) -> tuple[torch.nn.Module, torch.nn.Module]:
    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3), torch.nn.ReLU(), torch.nn.Flatten(), torch.nn.Linear(144, 2))
    twin = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3), torch.nn.ReLU(), torch.nn.Flatten(), torch.nn.Linear(144, 2))
    twin.load_state_dict(net.state_dict())
    return net, twin


def _train(net: torch.nn.Module, opt, sched, steps: int, seed: int = 1) -> None:
    gen = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        x = torch.randn(8, 3, 8, 8, generator=gen)
        loss = (net(x) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()


@pytest.mark.parametrize("foreach", [False, True])
def test_adam_and_schedule_match_torch_optim_bit_for_bit(foreach: bool) -> None:
    ours, theirs = _nets(0)
    factor = lambda t: 1.0 / (1 + t) ** 0.5  # noqa: E731
    opt = Adam(ours.parameters(), lr=3e-3, foreach=foreach)
    ref = torch.optim.Adam(theirs.parameters(), lr=3e-3, foreach=foreach)
    sched, ref_sched = LambdaSchedule(opt, factor), torch.optim.lr_scheduler.LambdaLR(ref, factor)
    _train(ours, opt, sched, 40)
    _train(theirs, ref, ref_sched, 40)
    for a, b in zip(ours.parameters(), theirs.parameters(), strict=True):
        assert torch.equal(a, b)
    assert opt.param_groups[0]["lr"] == ref.param_groups[0]["lr"]


def test_checkpoints_cross_both_ways() -> None:
    """A torch.optim checkpoint (earlier runs) loads into ours and goes on identically, and ours into torch's."""
    factor = lambda t: 0.99**t  # noqa: E731
    for first_ours in (False, True):
        a, b = _nets(3)
        make = {True: (Adam, LambdaSchedule), False: (torch.optim.Adam, torch.optim.lr_scheduler.LambdaLR)}
        opt_cls, sched_cls = make[first_ours]
        opt = opt_cls(a.parameters(), lr=1e-3)
        sched = sched_cls(opt, factor)
        _train(a, opt, sched, 10)
        b.load_state_dict(a.state_dict())
        other_cls, other_sched_cls = make[not first_ours]
        other = other_cls(b.parameters(), lr=1e-3)
        other_sched = other_sched_cls(other, factor)
        other.load_state_dict(opt.state_dict())
        other_sched.load_state_dict(sched.state_dict())
        _train(a, opt, sched, 10, seed=2)
        _train(b, other, other_sched, 10, seed=2)
        for x, y in zip(a.parameters(), b.parameters(), strict=True):
            assert torch.equal(x, y)


def test_refuses_a_state_for_other_parameters() -> None:
    net, _ = _nets(0)
    opt = Adam(net.parameters(), lr=1e-3)
    saved = Adam(list(net.parameters())[:2], lr=1e-3).state_dict()
    with pytest.raises(ValueError, match="parameters"):
        opt.load_state_dict(saved)


def test_training_with_it_does_not_import_torch_dynamo() -> None:
    """What the optimizer is for: a process that trains stays free of torch._dynamo (about 70 MB)."""
    code = ("import sys, torch\n"
            "from common.optim import Adam, LambdaSchedule\n"
            "net = torch.nn.Linear(3, 1); opt = Adam(net.parameters(), 1e-3); s = LambdaSchedule(opt, lambda t: 1.0)\n"
            "net(torch.ones(2, 3)).sum().backward(); torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)\n"
            "opt.step(); s.step(); opt.zero_grad()\n"
            "print('torch._dynamo' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
