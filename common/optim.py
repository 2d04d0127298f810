"""Adam and a step-size schedule without ``torch.optim``: the same numbers, step for step, in a smaller process.

``torch.optim``'s optimizers import ``torch._dynamo`` (with sympy and some 800 modules, about 70 MB of
resident memory) the first time one is built, in every process that trains: the agents, the critic, an
evaluation. Nothing here compiles, so ``Adam`` and ``LambdaSchedule`` do what ``torch.optim.Adam`` (no weight
decay, no amsgrad) and ``torch.optim.lr_scheduler.LambdaLR`` do, with the same tensor operations in the same
order, so they give bit-identical parameters (tests/test_optim.py compares them), and they read and write
those classes' ``state_dict`` layouts, so the checkpoints of earlier runs load.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

import torch


class Adam:
    """``torch.optim.Adam(params, lr, betas, eps, foreach=...)`` with one parameter group.

    ``foreach``: the multi-tensor update (``torch._foreach_*`` over all parameters at once), as
    ``torch.optim.Adam(foreach=True)``; False: one parameter at a time; None: as torch.optim chooses (the
    multi-tensor update on a GPU, one at a time on the CPU). The two round differently."""

    def __init__(self, params: Iterable[torch.nn.Parameter], lr: float, betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8, foreach: bool | None = None) -> None:
        self.params = list(params)
        if foreach is None:  # torch.optim's default: the multi-tensor update where all parameters are on a GPU
            foreach = bool(self.params) and all(p.device.type in ("cuda", "xpu") for p in self.params)
        self.betas = (float(betas[0]), float(betas[1]))
        self.eps = float(eps)
        self.foreach = bool(foreach)
        self.param_groups: list[dict[str, Any]] = [{"lr": float(lr)}]
        """What a schedule sets and a caller reads (``param_groups[0]["lr"]``), as in torch.optim."""
        self.state: dict[int, dict[str, torch.Tensor]] = {}
        """Per parameter index: ``step`` (a float32 scalar tensor), ``exp_avg``, ``exp_avg_sq``."""

    def zero_grad(self, set_to_none: bool = True) -> None:
        for p in self.params:
            if set_to_none:
                p.grad = None
            elif p.grad is not None:
                p.grad.detach_().zero_()

    def _state_of(self, index: int, p: torch.Tensor) -> dict[str, torch.Tensor]:
        if index not in self.state:
            self.state[index] = {"step": torch.tensor(0.0, dtype=torch.float32),
                                 "exp_avg": torch.zeros_like(p, memory_format=torch.preserve_format),
                                 "exp_avg_sq": torch.zeros_like(p, memory_format=torch.preserve_format)}
        return self.state[index]

    @torch.no_grad()
    def step(self) -> None:
        """One Adam step for every parameter with a gradient (a parameter without one is left alone)."""
        held = [(i, p) for i, p in enumerate(self.params) if p.grad is not None]
        if not held:
            return
        lr = self.param_groups[0]["lr"]
        if self.foreach:
            groups: dict[tuple[torch.device, torch.dtype], list[tuple[int, torch.Tensor]]] = {}
            for i, p in held:
                groups.setdefault((p.device, p.dtype), []).append((i, p))
            for members in groups.values():
                self._step_foreach(members, lr)
        else:
            for i, p in held:
                self._step_one(self._state_of(i, p), p, lr)

    def _step_one(self, state: dict[str, torch.Tensor], p: torch.Tensor, lr: float) -> None:
        """torch.optim.adam._single_tensor_adam, without the options we never use."""
        beta1, beta2 = self.betas
        grad = p.grad
        state["step"] += 1
        state["exp_avg"].lerp_(grad, 1 - beta1)
        state["exp_avg_sq"].mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
        step = state["step"].item()
        step_size = lr / (1 - beta1**step)
        bias_correction2_sqrt = (1 - beta2**step) ** 0.5
        denom = (state["exp_avg_sq"].sqrt() / bias_correction2_sqrt).add_(self.eps)
        p.addcdiv_(state["exp_avg"], denom, value=-step_size)

    def _step_foreach(self, members: list[tuple[int, torch.Tensor]], lr: float) -> None:
        """torch.optim.adam._multi_tensor_adam, without the options we never use."""
        beta1, beta2 = self.betas
        states = [self._state_of(i, p) for i, p in members]
        params = [p for _, p in members]
        grads = [p.grad for p in params]
        steps = [s["step"] for s in states]
        exp_avgs = [s["exp_avg"] for s in states]
        exp_avg_sqs = [s["exp_avg_sq"] for s in states]
        if steps[0].is_cpu:
            torch._foreach_add_(steps, torch.tensor(1.0, device="cpu"), alpha=1.0)
        else:
            torch._foreach_add_(steps, 1)
        torch._foreach_lerp_(exp_avgs, grads, 1 - beta1)
        torch._foreach_mul_(exp_avg_sqs, beta2)
        torch._foreach_addcmul_(exp_avg_sqs, grads, grads, 1 - beta2)
        step_size = [(lr / (1 - beta1 ** s.item())) * -1 for s in steps]
        bias_correction2_sqrt = [(1 - beta2 ** s.item()) ** 0.5 for s in steps]
        denom = torch._foreach_sqrt(exp_avg_sqs)
        torch._foreach_div_(denom, bias_correction2_sqrt)
        torch._foreach_add_(denom, self.eps)
        torch._foreach_addcdiv_(params, exp_avgs, denom, step_size)

    def state_dict(self) -> dict[str, Any]:
        """torch.optim.Adam's layout: ``state`` per parameter index, one entry in ``param_groups``."""
        group = {"lr": self.param_groups[0]["lr"], "betas": self.betas, "eps": self.eps, "weight_decay": 0,
                 "amsgrad": False, "maximize": False, "foreach": self.foreach, "capturable": False,
                 "differentiable": False, "fused": None, "decoupled_weight_decay": False,
                 "params": list(range(len(self.params)))}
        group.update({k: v for k, v in self.param_groups[0].items() if k != "lr"})
        return {"state": {i: {k: v.clone() for k, v in s.items()} for i, s in self.state.items()},
                "param_groups": [group]}

    def load_state_dict(self, saved: dict[str, Any]) -> None:
        """Ours or torch.optim.Adam's (a checkpoint of an earlier run), for the same parameters."""
        groups = saved["param_groups"]
        if len(groups) != 1 or len(groups[0]["params"]) != len(self.params):
            raise ValueError(f"optimizer state for {[len(g['params']) for g in groups]} parameters in "
                             f"{len(groups)} group(s); this optimizer has {len(self.params)} in one")
        self.param_groups[0].update({k: v for k, v in groups[0].items()
                                     if k in ("lr", "initial_lr")})
        self.state = {}
        for i, s in saved["state"].items():
            p = self.params[int(i)]
            self.state[int(i)] = {"step": torch.as_tensor(s["step"], dtype=torch.float32).clone(),
                                  "exp_avg": s["exp_avg"].to(p.device, p.dtype).clone(),
                                  "exp_avg_sq": s["exp_avg_sq"].to(p.device, p.dtype).clone()}


class LambdaSchedule:
    """``torch.optim.lr_scheduler.LambdaLR(optimizer, factor)``: after ``step()`` number n, the step size is
    the initial one times ``factor(n)`` (times ``factor(0)`` before the first)."""

    def __init__(self, optimizer: Adam, factor: Callable[[int], float]) -> None:
        self.optimizer, self.factor = optimizer, factor
        group = optimizer.param_groups[0]
        group.setdefault("initial_lr", group["lr"])
        self.base_lrs = [group["initial_lr"]]
        self.last_epoch = 0
        group["lr"] = self.base_lrs[0] * factor(0)

    def step(self) -> None:
        self.last_epoch += 1
        self.optimizer.param_groups[0]["lr"] = self.base_lrs[0] * self.factor(self.last_epoch)

    def state_dict(self) -> dict[str, Any]:
        """LambdaLR's layout (what its ``load_state_dict`` and ours read)."""
        lr = self.optimizer.param_groups[0]["lr"]
        return {"base_lrs": list(self.base_lrs), "last_epoch": self.last_epoch, "_step_count": self.last_epoch + 1,
                "_is_initial": False, "_get_lr_called_within_step": False, "_last_lr": [lr], "lr_lambdas": [None]}

    def load_state_dict(self, saved: dict[str, Any]) -> None:
        self.base_lrs = [float(x) for x in saved["base_lrs"]]
        self.last_epoch = int(saved["last_epoch"])
