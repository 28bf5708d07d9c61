"""Routing objectives: exact plug-in values, a gradient at independence, schedules, and toys where
the right routing is known (the expert choice must follow a task-token slot)."""

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from policy_synth import TINY_MODEL, make_episodes  # noqa: E402

from skillmemo.policy_client.analysis import routing_information  # noqa: E402
from skillmemo.policy_client.config import TrainConfig  # noqa: E402
from skillmemo.policy_client.moe import Router, load_balancing_loss  # noqa: E402
from skillmemo.policy_client.routing import (  # noqa: E402
    RouteInfoSchedule,
    SlotHeads,
    route_info_loss,
    slot_information,
)
from skillmemo.policy_client.trainer import train_policy  # noqa: E402

torch.set_num_threads(1)


def _slots(m=400, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 2, (m, 2), generator=g)  # (M, 2): two balanced binary slots


def test_plugin_slot_information_exact_values():
    tok = _slots()
    follows0 = torch.nn.functional.one_hot(tok[:, 0], 3).float()  # (M, 3): expert = slot 0's value
    info = slot_information(follows0, tok, (2, 2))
    assert info[0] == pytest.approx(1.0, abs=0.01)  # H(slot 0) = 1 bit, all of it in the gate
    assert info[1] == pytest.approx(0.0, abs=0.01)  # slot 1 independent of the gate
    uniform = torch.full((400, 3), 1 / 3)
    # Exactly 0 in real arithmetic; in float32 each joint p(e, v) is a sum of M = 400 rows and its
    # marginals sums of those, each off by at most ~M * eps relative (the summation order is the
    # kernel's: 1.7e-06 seen on an AMD EPYC, 0 here), so log(p / (pe pv)) is off by at most ~3 M eps
    # and I = sum p log(..) / ln 2 by at most 3 M eps / ln 2 = 2.1e-04.
    tol = 3 * 400 * torch.finfo(torch.float32).eps / math.log(2)
    assert slot_information(uniform, tok, (2, 2)).abs().max() <= tol
    # (B, H, N) gates take (B, K) tokens repeated over the chunk
    assert slot_information(follows0[:, None].expand(400, 4, 3), tok, (2, 2))[0] == pytest.approx(info[0])
    with pytest.raises(ValueError, match="do not match"):
        slot_information(follows0[:10, None].expand(10, 4, 3), tok, (2, 2))


def test_variational_bound_has_a_gradient_at_independence_and_plugin_does_not():
    tok = _slots()
    logits = torch.zeros(400, 3, requires_grad=True)  # task-independent routing: the stationary set
    torch.manual_seed(0)
    heads = SlotHeads(3, (2, 2))
    loss, info = route_info_loss("variational", logits.softmax(-1), tok, (2, 2), heads)
    loss.backward()
    g_var = logits.grad.norm().item()
    logits.grad = None
    route_info_loss("plugin", logits.softmax(-1), tok, (2, 2))[0].backward()
    g_plug = logits.grad.norm().item()
    assert g_var > 1e-3 and g_plug < 1e-7, (g_var, g_plug)
    assert (info <= 1.0 + 1e-6).all()  # a lower bound of I, at most H(slot) = 1 bit


def test_cap_stops_the_push():
    tok = _slots()
    logits = (8.0 * torch.nn.functional.one_hot(tok[:, 0], 3).float()).requires_grad_()  # ~1 bit about slot 0
    loss, info = route_info_loss("plugin", logits.softmax(-1), tok[:, :1], (2,), cap=0.5)
    assert info[0] > 0.5 and loss.item() == pytest.approx(-0.5)
    loss.backward()
    assert logits.grad is None or logits.grad.abs().max() == 0  # capped: no gradient left


def test_schedule_start_plateau_ramp():
    s = RouteInfoSchedule(0.2, start=10, ramp=4)
    assert [s.update(i, 1.0) for i in range(9, 15)] == pytest.approx([0, 0.05, 0.1, 0.15, 0.2, 0.2])
    p = RouteInfoSchedule(1.0, plateau=0.01, window=20)
    falling = [p.update(i, 10.0 * 0.9 ** i) for i in range(60)]
    assert max(falling) == 0.0 and p.on_step is None  # the MSE still falls fast: not yet
    flat = [p.update(60 + i, 0.018) for i in range(1000)]  # the EMA (0.98) has to catch up first
    assert p.on_step is not None and flat[-1] == 1.0


def _router_toy(kind, weight, steps=300, seed=0):
    """Router on h = [one-hot of slot 0, one-hot of slot 1, noise]: only the objective says what to route by."""
    torch.manual_seed(seed)
    router = Router(12, 4, 4, 16)
    heads = SlotHeads(4, (2, 2)) if kind == "variational" else None
    params = list(router.parameters()) + (list(heads.parameters()) if heads else [])
    opt = torch.optim.Adam(params, lr=3e-3)
    g = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        tok = torch.randint(0, 2, (64, 2), generator=g)
        h = torch.cat([torch.nn.functional.one_hot(tok[:, 0], 2), torch.nn.functional.one_hot(tok[:, 1], 2),
                       torch.randn(64, 8, generator=g)], -1).float()  # (B, 12)
        probs = router(h).probs  # (B, L, N)
        loss = 0.01 * load_balancing_loss(probs, 2)
        if kind != "off":
            loss = loss + weight * route_info_loss(kind, probs, tok, (2, 2), heads)[0]
        opt.zero_grad()
        loss.backward()
        opt.step()
    tok = torch.randint(0, 2, (2000, 2), generator=g)
    h = torch.cat([torch.nn.functional.one_hot(tok[:, 0], 2), torch.nn.functional.one_hot(tok[:, 1], 2),
                   torch.randn(2000, 8, generator=g)], -1).float()
    with torch.no_grad():
        top1 = torch.nn.functional.one_hot(router(h).probs[:, 0].argmax(-1), 4).float()  # (M, N) hard routing
    return slot_information(top1, tok, (2, 2))  # bits of the top-1 expert about each slot


@pytest.mark.parametrize("kind", ["plugin", "variational"])
def test_router_toy_learns_to_route_by_the_slots(kind):
    off = _router_toy("off", 0.0)
    on = _router_toy(kind, 1.0)
    assert off.sum() < 0.3, off  # load balancing alone: no reason to follow the task
    assert on.sum() > 1.0, (kind, on)  # of the 2 bits the two slots hold


@pytest.mark.timeout(1200)  # 188 s at 400 steps on one core beside a CPU hog: a deadline for a loaded machine
def test_trainer_route_info_makes_routing_carry_the_task():
    eps = make_episodes(3, pairs=((0, 0), (0, 1), (1, 0), (1, 1)))  # every pair: the task is 2 bits
    model = {**TINY_MODEL, "horizon": 8, "action_steps": 4}
    # 250 steps: I(top1; task) off / on = 0.06 / 1.50 bits (at 400: 0.23 / 1.50, at 200: 0.04 / 1.16),
    # so both bounds below hold with a margin of >= 0.5 bit
    base = dict(steps=250, batch_size=32, progress=False, log_every=100)
    off, _ = train_policy(eps, model, TrainConfig(**base))
    on, _ = train_policy(eps, model, TrainConfig(**base, route_info="variational", route_info_weight=1.0,
                                                 route_info_start=50, route_info_ramp=50))
    r_off, r_on = routing_information(off.policy, eps), routing_information(on.policy, eps)
    assert r_on["mi_top1_task_bits"] > 1.0 > r_off["mi_top1_task_bits"] + 0.3, (r_off["mi_top1_task_bits"], r_on["mi_top1_task_bits"])
    assert on.history[0]["route_info_w"] == 0.0 and on.history[-1]["route_info_w"] == 1.0  # warm-up, then on
    assert len(on.history[-1]["route_info_bits"]) == 2 and "route_info_bits" not in off.history[-1]
    assert np.isfinite([h["mse"] for h in on.history]).all()
