"""The MoE FFN (policy.dit.moe): routing, losses, dispatch, noise-routing cache, config, policy integration."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import dit_policy.models.moe as moe_mod
from dit_policy.config import ConfigError, DiTConfig, MoEConfig, PolicyConfig, load_config
from dit_policy.data.normalize import Normalizer
from dit_policy.models.dit import DiT
from dit_policy.models.moe import MoEFFN, expert_hidden, load_balancing_loss, route, router_z_loss
from dit_policy.models.policy import Policy
from tests.conftest import REPO
from tests.models.test_models import EMB, TO, _batch, _obs, _perturb, _stats

pytestmark = pytest.mark.usefixtures("one_thread")
DEBUG = REPO / "configs" / "debug.yaml"
D = 32


def _probe(cfg: MoEConfig) -> MoEFFN:
    """An MoE layer whose expert i outputs the unit vector e_i whatever its input (fc2 = 0, bias e_i): its
    output's first E dims are then each token's combination weights over the experts."""
    torch.manual_seed(0)
    layer = MoEFFN(D, 16, cfg)
    with torch.no_grad():
        for i, expert in enumerate(layer.experts):
            expert.fc2.weight.zero_()
            expert.fc2.bias.zero_()
            expert.fc2.bias[i] = 1.0
        layer.router.weight.normal_(0, 1.0)  # decisive, varied routing
    return layer


def _moe_policy(seed: int = 0, action_norm: str = "min_max", objective: str = "ddpm", **moe) -> Policy:
    torch.manual_seed(seed)
    cfg = PolicyConfig(obs_horizon=TO, action_horizon=4, action_exec=2, num_inference_steps=5, objective=objective,
                       dit=DiTConfig(size="tiny", moe=MoEConfig(**moe)))
    a_lo, a_hi = np.array([-1.0, -1.0, -1.0]), np.array([1.0, 1.0, 1.0])
    stats = {"state": _stats(np.full(EMB["state_dim"], -2.0), np.linspace(1.0, 3.0, EMB["state_dim"])),
             "action": _stats(a_lo, a_hi)}
    return Policy(cfg, EMB, Normalizer("toy", stats, "mean_std", action_norm))


# ---- routing and losses ------------------------------------------------------------------------------------


def test_route_picks_top_k_and_renormalizes() -> None:
    logits = torch.randn(10, 5, generator=torch.Generator().manual_seed(0))
    weights, idx, probs = route(logits, 2)
    assert weights.shape == idx.shape == (10, 2) and probs.shape == (10, 5)
    torch.testing.assert_close(probs, logits.softmax(-1))
    torch.testing.assert_close(weights.sum(-1), torch.ones(10))
    expected_idx = probs.argsort(-1, descending=True)[:, :2]
    assert torch.equal(idx, expected_idx)
    chosen = probs.gather(1, idx)
    torch.testing.assert_close(weights, chosen / chosen.sum(-1, keepdim=True))


@pytest.mark.parametrize("top_k", [1, 2, 3])
def test_token_routing_gives_each_token_k_experts_with_weights_summing_to_one(top_k: int) -> None:
    layer = _probe(MoEConfig(experts=4, top_k=top_k, router="token"))
    x = torch.randn(3, 5, D, generator=torch.Generator().manual_seed(1))
    y = layer(x)  # (B, H, D)
    assert y.shape == (3, 5, D)
    mix = y[..., :4]  # (B, H, E) combination weights per token
    assert ((mix > 1e-6).sum(-1) == top_k).all()  # k experts per token, each with a positive weight
    torch.testing.assert_close(mix.sum(-1), torch.ones(3, 5))
    torch.testing.assert_close(y[..., 4:], torch.zeros(3, 5, D - 4))
    # the weights are the router's renormalized top-k probabilities of that token
    w, idx, _ = route(layer.router(x.reshape(15, D)), top_k)
    dense = torch.zeros(15, 4).scatter(1, idx, w)
    torch.testing.assert_close(mix.reshape(15, 4), dense)
    assert len({tuple(r) for r in (mix.reshape(15, 4) > 1e-6).tolist()}) > 1  # tokens do differ in routing


def test_dispatch_equals_a_loop_over_tokens() -> None:
    torch.manual_seed(0)
    layer = MoEFFN(D, 24, MoEConfig(experts=5, top_k=2, shared_expert=True))
    x = torch.randn(2, 6, D)
    y = layer(x)
    tokens = x.reshape(12, D)
    w, idx, _ = route(layer.router(tokens), 2)
    expected = torch.stack([sum(w[n, j] * layer.experts[int(idx[n, j])](tokens[n]) for j in range(2))
                            + layer.shared(tokens[n]) for n in range(12)])
    torch.testing.assert_close(y.reshape(12, D), expected, rtol=1e-5, atol=1e-6)


def test_noise_routing_sends_all_tokens_of_a_sample_to_the_same_experts() -> None:
    layer = _probe(MoEConfig(experts=4, top_k=2, router="noise"))
    g = torch.Generator().manual_seed(2)
    x, route_in = torch.randn(6, 5, D, generator=g), torch.randn(6, D, generator=g)
    mix = layer(x, route_in)[..., :4]  # (B, H, E)
    torch.testing.assert_close(mix, mix[:, :1].expand_as(mix))  # every token of a sample: one mix
    assert ((mix > 1e-6).sum(-1) == 2).all()
    assert len({tuple(r) for r in (mix[:, 0] > 1e-6).tolist()}) > 1  # samples (other route_in) differ
    # the same router input -> the same experts, whatever the tokens
    same = layer(torch.randn(6, 5, D, generator=g), route_in[:1].expand(6, D))[..., :4]
    torch.testing.assert_close(same, same[:1, :1].expand_as(same))


def test_noise_router_reads_the_time_embedding_and_with_router_cond_the_condition() -> None:
    def mixes(router_cond: bool, cond: torch.Tensor) -> torch.Tensor:
        torch.manual_seed(0)
        trunk = DiT(D, 1, 2, 4, moe=MoEConfig(experts=4, top_k=1, every=1, router="noise", router_cond=router_cond))
        layer = trunk.blocks[0].mlp
        seen = []
        layer.register_forward_hook(lambda m, args, out: seen.append(args[1]))
        g = torch.Generator().manual_seed(3)
        trunk(torch.randn(4, 4, D, generator=g), torch.tensor([7, 7, 7, 50]), cond, torch.randn(4, 3, D, generator=g))
        return seen[0]  # (B, D) what the router read

    cond = torch.randn(4, D, generator=torch.Generator().manual_seed(4))
    plain, with_cond = mixes(False, cond), mixes(True, cond)
    torch.testing.assert_close(plain[0], plain[1])  # same t, other conditions: the same router input
    assert not torch.allclose(plain[0], plain[3])  # another t
    assert not torch.allclose(with_cond[0], with_cond[1])  # router_cond: the condition matters
    torch.testing.assert_close(with_cond - plain, cond)  # it reads time embedding + pooled condition


def test_load_balancing_loss_on_a_hand_made_router_output() -> None:
    ln3 = math.log(3.0)
    logits = torch.tensor([[ln3, 0.0], [ln3, 0.0], [ln3, 0.0], [0.0, ln3]])  # probs (.75,.25) x3, (.25,.75)
    _, idx, probs = route(logits, 1)
    assert idx.flatten().tolist() == [0, 0, 0, 1]
    # f = (3/4, 1/4); P = full-softmax means = ((3 * .75 + .25) / 4, (3 * .25 + .75) / 4) = (.625, .375)
    # E * sum f_i P_i = 2 * (.75 * .625 + .25 * .375) = 1.125  (top-1 renormalized probs would give 1.25)
    torch.testing.assert_close(load_balancing_loss(probs, idx), torch.tensor(1.125))
    # uniform probabilities and evenly spread assignments score 1 (= E * E * 1/E * 1/E)
    uniform = torch.zeros(6, 3).softmax(-1)
    spread = torch.tensor([[0], [1], [2], [0], [1], [2]])
    torch.testing.assert_close(load_balancing_loss(uniform, spread), torch.tensor(1.0))
    # top-2: f counts both assignments of a token; all of them on experts 0 and 1 of 3
    top2 = torch.tensor([[0, 1], [1, 0]])
    probs3 = torch.tensor([[0.5, 0.3, 0.2], [0.3, 0.5, 0.2]])  # P = (.4, .4, .2), f = (.5, .5, 0)
    torch.testing.assert_close(load_balancing_loss(probs3, top2), torch.tensor(3 * (0.5 * 0.4 + 0.5 * 0.4)))


def test_router_z_loss_value() -> None:
    ln3 = math.log(3.0)
    logits = torch.tensor([[0.0, 0.0], [ln3, 0.0]])  # logsumexp = ln 2, ln 4
    expected = (math.log(2.0) ** 2 + math.log(4.0) ** 2) / 2
    torch.testing.assert_close(router_z_loss(logits), torch.tensor(expected))


# ---- sizes and placement -----------------------------------------------------------------------------------


def test_expert_width_keeps_active_params_per_token_equal_to_the_dense_ffn() -> None:
    dense_hidden = int(D * 4.0)
    for top_k, shared in [(1, False), (2, False), (1, True), (3, True)]:
        cfg = MoEConfig(experts=8, top_k=top_k, shared_expert=shared)
        h = expert_hidden(D, 4.0, cfg)
        assert h * (top_k + shared) == dense_hidden  # 128 / (top_k + shared): divisible here
        torch.manual_seed(0)
        layer = MoEFFN(D, h, cfg)
        per_expert = sum(p.numel() for p in layer.experts[0].parameters())
        dense = DiT(D, 1, 2, 4).blocks[0].mlp
        # active = k routed (+ shared) experts: the same fc1/fc2 weights as the dense FFN, more output biases
        active_weights = (top_k + shared) * (per_expert - h - D)
        assert active_weights == dense.fc1.weight.numel() + dense.fc2.weight.numel()
    assert expert_hidden(D, 4.0, MoEConfig(experts=4, top_k=2, expert_hidden=40)) == 40


def test_every_places_moe_layers_in_blocks_with_index_mod_every_equal_every_minus_one() -> None:
    trunk = DiT(D, 4, 2, 4, moe=MoEConfig(experts=3, top_k=1, every=2))
    assert [isinstance(b.mlp, MoEFFN) for b in trunk.blocks] == [False, True, False, True]
    trunk = DiT(D, 3, 2, 4, moe=MoEConfig(experts=3, top_k=1, every=1))
    assert all(isinstance(b.mlp, MoEFFN) for b in trunk.blocks)
    assert not any(isinstance(b.mlp, MoEFFN) for b in DiT(D, 3, 2, 4, moe=MoEConfig()).blocks)  # experts=0


@pytest.mark.parametrize("override, key", [
    ("policy.dit.moe.experts=1", "policy.dit.moe.experts"),
    ("policy.dit.moe.top_k=5", "policy.dit.moe.top_k"),
    ("policy.dit.moe.router=expert_choice", "policy.dit.moe.router"),
    ("policy.dit.moe.router_cond=true", "policy.dit.moe.router_cond"),
    ("policy.dit.moe.every=3", "policy.dit.moe.every"),  # the debug trunk (tiny) has 2 blocks
    ("policy.dit.moe.every=0", "policy.dit.moe.every"),
    ("policy.dit.moe.aux_loss_coef=-1", "policy.dit.moe.aux_loss_coef"),
    ("policy.type=mlp_bc", "policy.dit.moe.experts"),
])
def test_moe_config_errors_name_the_key(override: str, key: str) -> None:
    with pytest.raises(ConfigError, match=f"'{key}'"):
        load_config(DEBUG, ["policy.dit.moe.experts=4", override])
    assert load_config(DEBUG, ["policy.dit.moe.experts=4"]).policy.dit.moe.top_k == 2  # the defaults are valid


# ---- the policy --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("router", ["token", "noise"])
def test_policy_loss_adds_the_weighted_moe_losses_and_every_expert_gets_a_gradient(router: str) -> None:
    policy = _moe_policy(experts=6, top_k=1, every=1, router=router, aux_loss_coef=0.3, z_loss_coef=0.05)
    _perturb(policy)
    batch = _batch(b=2)
    loss, metrics = policy(batch)
    expected = metrics["loss"] + 0.3 * metrics["moe/aux_loss"] + 0.05 * metrics["moe/z_loss"]
    torch.testing.assert_close(loss.detach(), expected)
    assert metrics["moe/aux_loss"] > 0.5 and metrics["moe/z_loss"] > 0
    counts = [metrics[f"moe/block{i}/counts"] for i in range(2)]
    assert all(int(c.sum()) == 2 * 4 for c in counts)  # B * H tokens, top-1
    assert any((c == 0).any() for c in counts)  # some expert got no token in this batch ...
    loss.backward()
    missing = [n for n, p in policy.named_parameters() if p.requires_grad and p.grad is None]
    assert missing == []  # ... yet every expert is in the graph (what DDP needs)


@pytest.mark.parametrize("router_cond, objective", [(False, "ddpm"), (True, "ddpm"), (False, "flow")])
def test_noise_routed_cached_inference_equals_uncached(router_cond: bool, objective: str, monkeypatch) -> None:
    policy = _moe_policy(action_norm="identity", objective=objective, experts=4, top_k=3, every=1, router="noise",
                         router_cond=router_cond, shared_expert=True)
    # off the AdaLN-Zero init so the experts shape the chunk; flow's Euler output is not clipped to [-1, 1],
    # so smaller weights keep it O(1), where 1e-6 is a few float32 ulps, not a loose bound
    _perturb(policy, std=0.3 if objective == "ddpm" else 0.1)
    calls = {"dispatch": 0, "router_rows": 0}
    real = moe_mod.dispatch

    def counting(*args, **kw):
        calls["dispatch"] += 1
        return real(*args, **kw)

    monkeypatch.setattr(moe_mod, "dispatch", counting)
    for block in policy.trunk.blocks:
        block.mlp.router.register_forward_hook(lambda m, a, o: calls.__setitem__("router_rows",
                                                                             calls["router_rows"] + a[0].shape[0]))
    obs, instr = _obs(b=3), ["reach the goal", "close the drawer", "press the button"]

    def chunk(cache: bool) -> tuple[torch.Tensor, dict]:
        policy.cfg.dit.moe.cache = cache
        calls.update(dispatch=0, router_rows=0)
        out = policy.predict_action_chunk(obs, instr, generator=torch.Generator().manual_seed(0))
        return out, dict(calls)

    (cached, c_calls), (plain, u_calls) = chunk(True), chunk(False)
    torch.testing.assert_close(cached, plain, rtol=0, atol=1e-6)
    steps, layers = 5, 2
    assert u_calls == {"dispatch": steps * layers, "router_rows": steps * layers * 3}
    if router_cond:  # per-sample routing from the cache: dispatch over samples, router once per step
        assert c_calls == {"dispatch": steps * layers, "router_rows": steps * layers * 3}
    else:  # one routing row per step decides for the batch, the experts run densely: no dispatch
        assert c_calls == {"dispatch": 0, "router_rows": steps * layers}
    # and the experts matter: swapping two experts' weights moves the chunk far beyond the tolerance
    with torch.no_grad():
        e = policy.trunk.blocks[0].mlp.experts
        for p, q in zip(e[0].parameters(), e[1].parameters()):
            tmp = p.clone()
            p.copy_(q)
            q.copy_(tmp)
    assert (chunk(True)[0] - cached).abs().max() > 1e-3


def test_moe_policy_save_load_exact(tmp_path: Path) -> None:
    policy = _moe_policy(experts=4, top_k=2, every=1, router="noise", router_cond=True, shared_expert=True,
                         expert_hidden=20, aux_loss_coef=0.02)
    _perturb(policy)
    policy.save_pretrained(tmp_path / "ckpt")
    loaded = Policy.from_pretrained(tmp_path / "ckpt")
    assert loaded.cfg == policy.cfg and loaded.cfg.dit.moe.expert_hidden == 20
    sd, sd2 = policy.state_dict(), loaded.state_dict()
    assert sd.keys() == sd2.keys() and any(".mlp.experts.3.fc2." in k for k in sd)
    for k in sd:
        torch.testing.assert_close(sd2[k], sd[k], rtol=0, atol=0, msg=k)  # exact: save -> load
    obs, instr = _obs(), ["reach the goal"] * 3
    a = policy.predict_action_chunk(obs, instr, generator=torch.Generator().manual_seed(0))
    b = loaded.predict_action_chunk(obs, instr, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(b, a, rtol=0, atol=0)  # exact: save -> load, the same ops


# ---- training, DDP, FSDP, fine-tuning ----------------------------------------------------------------------

MOE = ["policy.dit.moe.experts=4", "policy.dit.moe.top_k=2", "policy.dit.moe.every=2"]


def test_moe_policy_trains_through_train_and_logs_expert_usage(debug_overrides, monkeypatch):
    from accelerate import Accelerator

    from dit_policy.training.checkpoint import latest_checkpoint
    from dit_policy.training.loop import train

    logged = []
    monkeypatch.setattr(Accelerator, "log", lambda self, values, step=None, log_kwargs=None: logged.append(values))
    cfg = load_config(DEBUG, debug_overrides + ["name=moe", *MOE, "policy.dit.moe.shared_expert=true",
                                                "train.log_every=2"])
    summary = train(cfg)
    assert summary["end_step"] == 4 and math.isfinite(summary["final_loss"])
    moe = summary["moe"]
    assert list(moe["blocks"]) == ["block1"] and moe["window_steps"] == 2  # tiny: 2 blocks, every 2 -> block 1
    fig = moe["blocks"]["block1"]
    assert fig["assignments"] == 2 * 16 * 8 * 2  # window steps x batch x horizon x top_k
    assert abs(sum(fig["load"]) - 1) < 1e-5 and fig["dead"] == sum(v == 0 for v in fig["load"])
    assert 0 < fig["entropy"] <= math.log(4) + 1e-6
    assert 0 < moe["aux_loss"] <= 4 and moe["z_loss"] > 0  # E * sum f P lies in (0, E]
    assert [sorted(k for k in logs if k.startswith("moe/")) for logs in logged] == [sorted(
        ["moe/aux_loss", "moe/z_loss", "moe/block1/entropy", "moe/block1/dead_experts",
         *[f"moe/block1/load_e{j}" for j in range(4)]])] * 2  # at steps 2 and 4
    assert logged[-1]["moe/block1/load_e0"] == fig["load"][0]
    policy = Policy.from_pretrained(latest_checkpoint(cfg.run_dir))
    assert isinstance(policy.trunk.blocks[1].mlp, MoEFFN) and policy.trunk.blocks[1].mlp.shared is not None
    chunk = policy.predict_action_chunk({"state": torch.zeros(2, 2, 39)}, ["close the drawer"] * 2)
    assert chunk.shape == (2, 8, 4) and torch.isfinite(chunk).all()


def _launch(args: list[str]) -> subprocess.CompletedProcess:
    env = {**os.environ, "WANDB_MODE": "offline", "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-m", *args], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=600)


@pytest.mark.slow
def test_two_process_ddp_with_moe_where_batches_leave_experts_unused(debug_overrides, tmp_path):
    """Noise routing, batches of 1: each rank routes a step's tokens to 1 of 4 experts, so most experts get no
    token on a rank; DDP (without find_unused_parameters) must still see all of them reach the loss."""
    proc = _launch(["accelerate.commands.launch", "--config_file", "launch/cpu_2proc.yaml", "train.py",
                    "--config", str(DEBUG), *debug_overrides, "name=ddp_moe", "policy.dit.moe.experts=4",
                    "policy.dit.moe.top_k=1", "policy.dit.moe.every=1", "policy.dit.moe.router=noise",
                    "train.batch_size=1"])
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((tmp_path / "runs" / "ddp_moe" / "summary.json").read_text())
    assert summary["num_processes"] == 2 and summary["end_step"] == 4
    for fig in summary["moe"]["blocks"].values():
        assert fig["assignments"] == 2 * 1 * 8 * 1  # all-reduced: 2 ranks x batch 1 x horizon 8 x top-1
        assert fig["dead"] >= 2  # at most 2 of 4 experts got a token this step
    Policy.from_pretrained(tmp_path / "runs" / "ddp_moe" / "checkpoints" / "step_4")


@pytest.mark.slow
def test_fsdp2_with_dit_block_as_wrap_unit_trains_an_moe_trunk_like_one_process():
    """fully_shard on every DiTBlock (launch/fsdp.yaml's wrap policy) on 2 CPU processes: ranks route to
    different experts, and the sharded training equals one process averaging both ranks' gradients."""
    proc = _launch(["torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29537",
                    "tests/fsdp_moe_worker.py"])
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["wrapped_blocks"] == 2 and out["sharded"] > 0
    rank0, rank1 = out["used"]
    assert any(a != b for a, b in zip(rank0, rank1))  # the ranks' routing differed at some step / layer
    assert not all(all(layer) for step in rank0 for layer in step)  # and left experts unused
    assert out["max_update"] > 1e-2 and out["max_abs_diff"] < 1e-5


@pytest.fixture(scope="module")
def moe_ckpt(debug_data, tmp_path_factory):
    """A 2-step debug checkpoint with token-routed MoE FFNs (4 experts, top-2, shared expert) in both blocks."""
    from dit_policy.training.loop import train

    root = tmp_path_factory.mktemp("moe_ft")
    train(load_config(DEBUG, [f"data.root={debug_data}", f"run_root={root / 'runs'}", "data.generate.enabled=false",
                              "name=pre", "train.steps=2", "train.ckpt_every=2", *FT_MOE]))
    return root / "runs" / "pre" / "checkpoints" / "last"


FT_MOE = ["policy.dit.moe.experts=4", "policy.dit.moe.top_k=2", "policy.dit.moe.every=1",
          "policy.dit.moe.shared_expert=true"]


def _ft(moe_ckpt, debug_data, tmp_path, name: str, *extra: str):
    from tests.models.test_finetune import _robot

    data = tmp_path / "arm_b_7x2"  # a new robot (7-D state, 2-D action), written once per test
    data = data if data.is_dir() else _robot(tmp_path, "arm_b", 7, 2)
    return load_config(DEBUG, [f"run_root={tmp_path / 'runs'}", f"name={name}", "data.generate.enabled=false",
                               f"data.root={data}", f"init_from={moe_ckpt}",
                               "train.steps=3", "train.ckpt_every=3", "train.warmup_steps=1", *extra])


def test_lora_covers_every_expert(moe_ckpt, debug_data, tmp_path):
    from peft.tuners.lora import LoraLayer
    from safetensors.torch import load_file

    from dit_policy.models.finetune import build_finetune_policy, lora_targets
    from dit_policy.training.loop import train

    cfg = _ft(moe_ckpt, debug_data, tmp_path, "lora", *FT_MOE, "finetune.mode=lora", "finetune.lora_rank=2")
    policy = build_finetune_policy(cfg, [], {}, cfg.run_dir)
    experts = {f"blocks.{b}.mlp.{e}.{fc}" for b in range(2) for e in [*(f"experts.{i}" for i in range(4)), "shared"]
               for fc in ("fc1", "fc2")}
    targets = set(lora_targets(policy.trunk))
    assert experts <= targets and not any("router" in t for t in targets)
    assert len(targets) == len(experts) + 2 * 6  # + q, kv, proj of both attentions per block
    for name in experts:
        assert isinstance(policy.trunk.get_submodule(name), LoraLayer), name
    assert not policy.trunk.blocks[0].mlp.router.weight.requires_grad  # the router stays as pretrained
    train(cfg)  # LoRA training changes the (merged) expert weights of the exported checkpoint
    before, after = load_file(str(moe_ckpt / "model.safetensors")), load_file(
        str(cfg.run_dir / "checkpoints" / "last" / "model.safetensors"))
    assert before.keys() <= after.keys() and not any("lora" in k for k in after)
    moved = [k for k in before if ".mlp.experts." in k and k.endswith("weight")
             and (after[k] - before[k]).abs().max() > 1e-6]
    assert len(moved) >= 8  # most of the 16 expert weight matrices learned something through LoRA
    k = "trunk.blocks.0.mlp.router.weight"
    torch.testing.assert_close(after[k], before[k], rtol=0, atol=0)  # exact: the router is frozen under LoRA


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["full", "adapters", "adapters_and_head", "lora"])
def test_every_finetune_mode_runs_on_an_moe_checkpoint(moe_ckpt, debug_data, tmp_path, mode):
    from dit_policy.training.checkpoint import latest_checkpoint
    from dit_policy.training.loop import train

    cfg = _ft(moe_ckpt, debug_data, tmp_path, mode, *FT_MOE, f"finetune.mode={mode}", "finetune.lora_rank=2")
    summary = train(cfg)
    assert summary["end_step"] == 3 and set(summary["moe"]["blocks"]) == {"block0", "block1"}
    policy = Policy.from_pretrained(latest_checkpoint(cfg.run_dir))
    assert policy.embodiment_names == ["sawyer_metaworld", "arm_b"]
    chunk = policy.predict_action_chunk({"state": torch.zeros(1, 2, 7)}, ["move arm_b"], embodiment="arm_b")
    assert chunk.shape == (1, 8, 2) and torch.isfinite(chunk).all()


def test_finetune_of_an_moe_checkpoint_must_restate_its_moe_settings(moe_ckpt, debug_data, tmp_path):
    from dit_policy.training.loop import train

    with pytest.raises(ConfigError, match="'policy.dit.moe.experts': 0 conflicts with the init_from checkpoint"):
        train(_ft(moe_ckpt, debug_data, tmp_path, "dense"))
    with pytest.raises(ConfigError, match="'policy.dit.moe.router': 'noise' conflicts"):
        train(_ft(moe_ckpt, debug_data, tmp_path, "noise", *FT_MOE, "policy.dit.moe.router=noise"))
