"""Fine-tuning a pretrained checkpoint on a new robot: load report, modes, frozen weights, export, errors."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch
import yaml
from accelerate.utils import set_seed
from safetensors.torch import load_file, save_file

from data_tools.shards import Episode, load_manifest, write_dataset
from dit_policy.config import ConfigError, load_config
from dit_policy.models.finetune import build_finetune_policy, lora_targets, param_groups
from dit_policy.models.policy import Policy
from dit_policy.training.checkpoint import latest_checkpoint
from dit_policy.training.loop import train
from tests.conftest import REPO

pytestmark = pytest.mark.usefixtures("one_thread")
DEBUG = REPO / "configs" / "debug.yaml"
OLD, NEW = "sawyer_metaworld", "arm_b"  # the debug checkpoint's robot (39/4) and the new one (7/2)
LORA_MODULES = ("attn.q", "attn.kv", "attn.proj", "cross.q", "cross.kv", "cross.proj", "mlp.fc1", "mlp.fc2")


def _robot(root, name: str, s_dim: int, a_dim: int, episodes: int = 6, seed: int = 0) -> str:
    """A tiny dataset of robot `name`, in units far from the MetaWorld ones (x 0.1)."""
    rng = np.random.default_rng(seed)

    def eps():
        for i in range(episodes):
            t = int(rng.integers(8, 14))
            meta = {"dataset": name, "embodiment": name, "task": f"{name}-task", "fps": 10,
                    "instruction": f"move {name}", "segments": [{"start": 0, "end": t, "instruction": f"move {name}"}]}
            yield Episode(f"{name}__{i:03d}", meta, (rng.normal(size=(t, s_dim)) * 0.1).astype(np.float32),
                          (rng.uniform(-1, 1, size=(t, a_dim)) * 0.1).astype(np.float32))

    emb = {"name": name, "state_dim": s_dim, "action_dim": a_dim, "state_names": [f"s{i}" for i in range(s_dim)],
           "action_names": [f"a{i}" for i in range(a_dim)], "fps": 10, "action_space": "joint", "cameras": []}
    out = root / f"{name}_{s_dim}x{a_dim}"
    write_dataset(out, eps(), embodiment=emb, dataset_name=name, tasks=[f"{name}-task"],
                  instructions={f"{name}-task": {"train": [f"move {name}"], "heldout": []}},
                  provenance={"generator": "test"}, episodes_per_shard=3)
    return str(out)


@pytest.fixture(scope="module")
def setup(debug_data, tmp_path_factory):
    """A 2-step debug (MetaWorld, tiny DiT) checkpoint and a new robot's dataset."""
    root = tmp_path_factory.mktemp("ft")
    train(load_config(DEBUG, [f"data.root={debug_data}", f"run_root={root / 'runs'}", "data.generate.enabled=false",
                              "name=pre", "train.steps=2", "train.ckpt_every=2"]))
    return {"ckpt": root / "runs" / "pre" / "checkpoints" / "last", "new": _robot(root, NEW, 7, 2), "root": root}


def _cfg(setup, tmp_path, name: str, *extra: str):
    return load_config(DEBUG, [f"run_root={tmp_path / 'runs'}", f"name={name}", "data.generate.enabled=false",
                               f"data.root={setup['new']}", f"init_from={setup['ckpt']}", "train.steps=3",
                               "train.ckpt_every=3", "train.warmup_steps=1", *extra])


def _report(run_dir) -> dict:
    return json.loads((run_dir / "init_report.json").read_text())


def _plain(name: str) -> str:
    """LoRA-wrapped name -> the plain name of the checkpoint."""
    return name.replace(".base_layer.", ".")


def _expected_trainable(mode: str, ck_keys: list[str], raw_keys: list[str]) -> set[str]:
    new = {k for k in raw_keys if k.startswith(f"adapters.{NEW}.")}
    if mode == "full":  # all but the old robot's adapter (absent from the data)
        return {k for k in raw_keys if not k.startswith(f"adapters.{OLD}.")}
    if mode == "adapters":
        return new
    if mode == "adapters_and_head":
        return new | {"trunk.final_adaLN.1.weight", "trunk.final_adaLN.1.bias"}
    return new | {k for k in raw_keys if ".lora_" in k}


def test_load_report_lists_loaded_created_skipped(setup, tmp_path, capsys):
    ck = load_file(str(setup["ckpt"] / "model.safetensors"))
    cfg = _cfg(setup, tmp_path, "report", "finetune.mode=adapters")
    policy = build_finetune_policy(cfg, *_data(cfg), cfg.run_dir)
    rep = _report(cfg.run_dir)
    assert rep["embodiments"] == {"checkpoint": [OLD], "new": [NEW], "in_data": [NEW]}
    assert policy.embodiment_names == [OLD, NEW]
    assert sorted(rep["loaded"]) == sorted(ck)  # every checkpoint tensor is used
    assert rep["created"] and all(k.startswith(f"adapters.{NEW}.") for k in rep["created"])
    assert sorted(rep["loaded"] + rep["created"]) == sorted(policy.state_dict()) and rep["skipped"] == []
    for k in rep["loaded"]:
        # exact: a copy of the checkpoint tensor
        torch.testing.assert_close(policy.state_dict()[k], ck[k], rtol=0, atol=0)
    line = [x for x in capsys.readouterr().out.splitlines() if x.startswith("init_from")]
    assert len(line) == 1 and f"loaded {len(ck)} tensors" in line[0] and "parameters train" in line[0]
    # a checkpoint tensor the new model does not use is skipped; a new model tensor not in it is created
    drop = load_config(DEBUG, ["policy.lang_dropout=0.1"]).policy
    with_null = Policy(drop, policy.embodiments[OLD], policy.normalizers[OLD])
    with_null.load_state_dict(ck, strict=False)
    with_null.save_pretrained(tmp_path / "null_ckpt")
    cfg2 = _cfg(setup, tmp_path, "report2", f"init_from={tmp_path / 'null_ckpt'}")
    build_finetune_policy(cfg2, *_data(cfg2), cfg2.run_dir)
    assert _report(cfg2.run_dir)["skipped"] == ["null_lang"]
    cfg3 = _cfg(setup, tmp_path, "report3", "policy.lang_dropout=0.1")
    build_finetune_policy(cfg3, *_data(cfg3), cfg3.run_dir)
    assert "null_lang" in _report(cfg3.run_dir)["created"]


def _data(cfg):
    from dit_policy.data.mixture import embodiments_and_normalizers

    m = load_manifest(cfg.data.root)
    return embodiments_and_normalizers([m], cfg.data.state_norm, cfg.data.action_norm)


@pytest.mark.parametrize("mode", ["full", "adapters", "adapters_and_head", "lora"])
def test_mode_trains_exactly_its_params(setup, tmp_path, mode):
    # no weight decay: it alone would move every trainable tensor a little, gradient or not
    cfg = _cfg(setup, tmp_path, mode, f"finetune.mode={mode}", "finetune.lora_rank=2", "train.weight_decay=0")
    set_seed(cfg.train.seed)  # what train() builds before step 0, for the tensors not in the checkpoint
    init = build_finetune_policy(cfg, *_data(cfg), tmp_path / "scratch", main_process=False).state_dict()
    train(cfg)
    ck = load_file(str(setup["ckpt"] / "model.safetensors"))
    last = latest_checkpoint(cfg.run_dir)
    raw = load_file(str(last / "train_state" / "model.safetensors"))  # the trained weights (LoRA form)
    ema = load_file(str(last / "model.safetensors"))  # the exported (EMA, merged) weights
    rep = _report(cfg.run_dir)
    trainable = set(rep["trainable"]["tensors"])
    assert trainable == _expected_trainable(mode, list(ck), list(raw))
    assert rep["trainable"]["params"] == sum(raw[k].numel() for k in trainable)
    for k, v in raw.items():
        if k in trainable:
            # AdamW moves a tensor by ~lr * |g| / (|g| + 1e-8) per step: ~1e-3 (lr) for a clear gradient, ~9e-5
            # at least (measured) for LoRA A matrices, whose gradient goes through the zero-initialized B; a
            # rounding residue of a zero gradient (|g| <= 1e-12) would move it < 1e-6 in these 3 steps
            moved = (v - init[k]).abs().max().item()
            assert moved > 1e-5, f"{k} did not train ({moved:.2e})"
            continue
        torch.testing.assert_close(v, init[k], rtol=0, atol=0, msg=k)  # exact: frozen, no update touched it
        if _plain(k) in ck:  # frozen: bit-identical to the checkpoint, raw and exported
            torch.testing.assert_close(v, ck[_plain(k)], rtol=0, atol=0, msg=k)
            if mode != "lora" or not k.startswith("trunk."):
                # exact: EMA of an unchanged tensor moves it by s - p = 0
                torch.testing.assert_close(ema[k], ck[k], rtol=0, atol=0, msg=k)
    if mode == "lora":
        assert not any("lora_" in k or "base_layer" in k for k in ema)  # merged into plain weights
        assert len(rep["lora"]["targets"]) == len(LORA_MODULES) * 2  # tiny DiT: 2 blocks
        fc1 = [k for k in ck if k.endswith("mlp.fc1.weight")]  # the merged (alpha / r) B A: measured 2e-3
        assert fc1 and all((ema[k] - ck[k]).abs().max() > 1e-5 for k in fc1)
    # the exported checkpoint is a plain one that serves both robots in their own dims and units
    policy = Policy.from_pretrained(last)
    assert policy.embodiment_names == [OLD, NEW]
    assert policy.normalizers[OLD].to_dict() == Policy.from_pretrained(setup["ckpt"]).normalizers[OLD].to_dict()
    g = torch.Generator().manual_seed(0)
    old = policy.predict_action_chunk({"state": torch.zeros(2, 2, 39)}, ["reach the goal"] * 2, generator=g)
    new = policy.predict_action_chunk({"state": torch.zeros(2, 2, 7)}, [f"move {NEW}"] * 2, embodiment=NEW)
    assert old.shape == (2, 8, 4) and new.shape == (2, 8, 2) and torch.isfinite(old).all()
    stats = load_manifest(setup["new"])["stats"]["action"]
    assert (new.numpy() >= np.array(stats["min"]) - 1e-5).all() and (new.numpy() <= np.array(stats["max"]) + 1e-5).all()
    if mode == "adapters":  # nothing the old robot uses changed: the very same actions as the checkpoint's
        ref = Policy.from_pretrained(setup["ckpt"]).predict_action_chunk(
            {"state": torch.zeros(2, 2, 39)}, ["reach the goal"] * 2, generator=torch.Generator().manual_seed(0))
        torch.testing.assert_close(old, ref, rtol=0, atol=0)  # exact: the same frozen tensors, the same ops


def test_lora_export_matches_the_lora_model(setup, tmp_path):
    cfg = _cfg(setup, tmp_path, "lora_export", "finetune.mode=lora", "finetune.lora_rank=4", "finetune.lora_alpha=8")
    policy = build_finetune_policy(cfg, *_data(cfg), cfg.run_dir)
    names = lora_targets(policy.trunk)
    assert sorted({n.split(".", 2)[2] for n in names}) == sorted(LORA_MODULES)
    torch.manual_seed(0)
    for name, p in policy.named_parameters():
        if "lora_" in name:
            p.data.normal_(0, 0.1)  # a trained-looking, non-zero LoRA update
    policy.save_pretrained(tmp_path / "export")
    plain = Policy.from_pretrained(tmp_path / "export")  # no peft in sight
    assert not any("lora" in k for k in plain.state_dict())
    for emb, s_dim in ((OLD, 39), (NEW, 7)):
        obs = {"state": torch.randn(3, 2, s_dim) * 0.1}
        out = plain.predict_action_chunk(obs, ["reach the goal"] * 3, emb, torch.Generator().manual_seed(1))
        ref = policy.predict_action_chunk(obs, ["reach the goal"] * 3, emb, torch.Generator().manual_seed(1))
        torch.testing.assert_close(out, ref, rtol=1e-4, atol=1e-5)


def test_resume_of_a_finetune_run_ignores_init_from(setup, tmp_path):
    init = tmp_path / "init_copy"
    shutil.copytree(setup["ckpt"], init)
    args = [f"init_from={init}", "finetune.mode=lora", "finetune.lora_rank=2", "train.steps=3", "train.ckpt_every=1"]
    train(_cfg(setup, tmp_path, "whole", *args))
    train(_cfg(setup, tmp_path, "cut", *args, "train.stop_at=1"))
    shutil.rmtree(init)  # resume restores from the run's own checkpoint, never from init_from
    summary = train(_cfg(setup, tmp_path, "cut", *args, "resume=true"))
    assert summary["start_step"] == 1 and summary["end_step"] == 3
    for rel in ("train_state/model.safetensors", "model.safetensors"):
        a = load_file(str(tmp_path / "runs" / "whole" / "checkpoints" / "step_3" / rel))
        b = load_file(str(tmp_path / "runs" / "cut" / "checkpoints" / "step_3" / rel))
        assert a.keys() == b.keys()
        for k in a:
            # exact: the same ops on the same batches in the same order
            torch.testing.assert_close(b[k], a[k], rtol=0, atol=0, msg=k)
    with pytest.raises(ConfigError, match="'finetune.mode': 'full' but run .* was started with 'lora'"):
        train(_cfg(setup, tmp_path, "cut", *args, "resume=true", "finetune.mode=full"))


def test_pretrained_lr_scale_slows_only_loaded_tensors(setup, tmp_path):
    cfg = _cfg(setup, tmp_path, "groups", "finetune.pretrained_lr_scale=0.1")
    policy = build_finetune_policy(cfg, *_data(cfg), tmp_path / "scratch", main_process=False)
    fresh, old = param_groups(policy, 1e-3, 0.1)
    names = {id(p): n for n, p in policy.named_parameters()}
    assert {names[id(p)] for p in fresh["params"]} == {n for n, _ in policy.named_parameters()
                                                       if n.startswith(f"adapters.{NEW}.")}
    assert all(names[id(p)] in policy.pretrained_tensors for p in old["params"])
    assert (fresh["lr"], old["lr"]) == (1e-3, pytest.approx(1e-4))
    assert len(param_groups(policy, 1e-3, 1.0)) == 1
    # trained: the trunk moves far less than with one lr, the new robot's adapter about as much
    ck = load_file(str(setup["ckpt"] / "model.safetensors"))
    moved = {}
    for scale in (1.0, 0.01):
        c = _cfg(setup, tmp_path, f"scale_{scale}", f"finetune.pretrained_lr_scale={scale}", "train.ema_decay=0")
        train(c)
        raw = load_file(str(latest_checkpoint(c.run_dir) / "train_state" / "model.safetensors"))
        init = build_finetune_policy(c, *_data(c), tmp_path / "scratch", main_process=False).state_dict()
        moved[scale] = {part: max((raw[k] - (ck[k] if k in ck else init[k])).abs().max().item()
                                  for k in raw if k.startswith(prefix))
                        for part, prefix in (("trunk", "trunk."), ("new", f"adapters.{NEW}."))}
    assert moved[0.01]["trunk"] < 0.1 * moved[1.0]["trunk"]
    assert moved[0.01]["new"] > 0.5 * moved[1.0]["new"]
    assert _report(tmp_path / "runs" / "scale_0.01")["pretrained_lr_scale"] == 0.01
    with pytest.raises(ConfigError, match="'finetune.pretrained_lr_scale': 1.0 but run .* was started with 0.01"):
        train(_cfg(setup, tmp_path, "scale_0.01", "resume=true"))


def test_adapter_init_copies_the_old_robots_adapter_on_matched_dims(setup, tmp_path):
    maps = ["finetune.state_map={s0: hand_x, s3: -gripper_dist}", "finetune.action_map={a0: delta_x, a1: -gripper}"]
    cfg = _cfg(setup, tmp_path, "ainit", f"finetune.adapter_init={OLD}", *maps)
    set_seed(cfg.train.seed)
    fresh = build_finetune_policy(_cfg(setup, tmp_path, "fresh"), *_data(cfg), tmp_path / "f", main_process=False)
    set_seed(cfg.train.seed)
    policy = build_finetune_policy(cfg, *_data(cfg), cfg.run_dir)
    old, new, ref = policy.adapters[OLD].state_dict(), policy.adapters[NEW].state_dict(), \
        fresh.adapters[NEW].state_dict()
    names = policy.embodiments[OLD]["state_names"]
    s_cols, a_old = [names.index("hand_x"), names.index("gripper_dist")], [0, 3]  # delta_x, gripper
    w = new["state_enc.mlp.0.weight"]  # (D, 7)
    sign = torch.tensor([1.0, -1.0])  # '-name': the opposite direction
    # exact: a column copy times +-1
    torch.testing.assert_close(w[:, [0, 3]], old["state_enc.mlp.0.weight"][:, s_cols] * sign, rtol=0, atol=0)
    torch.testing.assert_close(w[:, [1, 2, 4, 5, 6]], ref["state_enc.mlp.0.weight"][:, [1, 2, 4, 5, 6]],
                               rtol=0, atol=0)  # unmatched dims keep their fresh weights
    for k in ("state_enc.mlp.0.bias", "state_enc.mlp.2.weight", "state_enc.pos", "state_enc.pool.1.weight",
              "action_in.bias"):
        torch.testing.assert_close(new[k], old[k], rtol=0, atol=0, msg=k)  # exact: copied
    # exact: a column copy times +-1
    torch.testing.assert_close(new["action_in.weight"], old["action_in.weight"][:, a_old] * sign, rtol=0, atol=0)
    torch.testing.assert_close(new["action_out.weight"], old["action_out.weight"][a_old] * sign[:, None],
                               rtol=0, atol=0)
    # exact: a copy times +-1
    torch.testing.assert_close(new["action_out.bias"], old["action_out.bias"][a_old] * sign, rtol=0, atol=0)
    rep = _report(cfg.run_dir)["adapter_init"]
    assert rep["from"] == OLD and rep["state"] == {"s0": "hand_x", "s3": "-gripper_dist"}
    assert rep["action"] == {"a0": "delta_x", "a1": "-gripper"} and f"adapters.{NEW}.state_enc.pos" in rep["copied"]
    # the old robot's own adapter is untouched, and training starts from the copy
    torch.testing.assert_close(old["action_out.weight"], fresh.adapters[OLD].state_dict()["action_out.weight"],
                               rtol=0, atol=0)
    assert train(cfg)["end_step"] == 3
    for bad, match in ((["finetune.adapter_init=arm_z"], r"'finetune\.adapter_init': 'arm_z' is not a robot"),
                       ([f"finetune.adapter_init={OLD}", "finetune.state_map={s9: hand_x}"],
                        r"'finetune\.state_map': 's9' is not a state name of the new robot"),
                       ([f"finetune.adapter_init={OLD}", "finetune.action_map={a0: yaw}"],
                        rf"'finetune\.action_map': 'yaw' is not an action name of '{OLD}'")):
        with pytest.raises(ConfigError, match=match):
            build_finetune_policy(_cfg(setup, tmp_path, "bad", *bad), *_data(cfg), tmp_path / "b", main_process=False)


def test_adapter_init_of_an_mlp_bc_head_maps_rows_per_horizon_step(setup, tmp_path):
    from dit_policy.config import DiTConfig, PolicyConfig
    from dit_policy.models.finetune import init_adapter_from
    from dit_policy.models.policy import read_checkpoint

    _, ck_specs, ck_norms, _ = read_checkpoint(setup["ckpt"])
    specs, norms = _data(_cfg(setup, tmp_path, "mlp"))
    cfg = PolicyConfig(type="mlp_bc", dit=DiTConfig(size="tiny"), obs_horizon=2, action_horizon=3, action_exec=2, mlp_hidden=16,
                       mlp_layers=1)
    policy = Policy(cfg, ck_specs + specs, ck_norms | norms)
    init_adapter_from(policy, NEW, OLD, {}, {"a0": "-gripper", "a1": "delta_z"})
    old = policy.adapters[OLD].head_out.weight.view(3, 4, 16)  # (H, A_old, hidden)
    new = policy.adapters[NEW].head_out.weight.view(3, 2, 16)
    torch.testing.assert_close(new[:, 0], -old[:, 3], rtol=0, atol=0)  # exact: a copy times -1
    torch.testing.assert_close(new[:, 1], old[:, 2], rtol=0, atol=0)  # exact: a copy


def test_vision_encoder_loads_where_shapes_fit(setup, tmp_path):
    vis = ["policy.vision.model=test_resnet", "policy.vision.image_size=32"]
    one = load_config(DEBUG, [*vis, "policy.vision.cameras=[corner2]"]).policy
    base = Policy.from_pretrained(setup["ckpt"])
    with_cam = Policy(one, base.embodiments[OLD], base.normalizers[OLD])
    with_cam.load_state_dict(base.state_dict(), strict=False)
    with_cam.save_pretrained(tmp_path / "cam_ckpt")
    cfg = _cfg(setup, tmp_path, "two_cams", f"init_from={tmp_path / 'cam_ckpt'}", *vis,
               "policy.vision.cameras=[corner2,gripperPOV]")
    policy = build_finetune_policy(cfg, *_data(cfg), cfg.run_dir)
    rep = _report(cfg.run_dir)
    assert {"vision.cam_emb", "vision.pool.0.weight"} <= set(rep["created"]) & set(rep["skipped"])
    assert "created fresh" in rep["notes"]["vision.cam_emb"]
    backbone = [k for k in with_cam.state_dict() if k.startswith("vision.backbones.")]
    assert backbone and set(backbone) <= set(rep["loaded"])
    assert policy.vision.cam_emb.shape[0] == 2


def test_trunk_of_another_size_names_the_key_and_tensor(setup, tmp_path):
    cfg = _cfg(setup, tmp_path, "wide", "policy.dit.width=48")
    with pytest.raises(ConfigError, match=r"'policy\.dit\.width': 48 .* \(32\).*tensor 'trunk\.") as err:
        build_finetune_policy(cfg, *_data(cfg), cfg.run_dir)
    assert "\n" not in str(err.value)
    # a checkpoint whose weights do not fit its own config: the tensor and both shapes are named
    bad = tmp_path / "bad_ckpt"  # an export edited by hand (no manifest: its hashes would refuse the edit)
    shutil.copytree(setup["ckpt"], bad, ignore=shutil.ignore_patterns("train_state", "manifest.json"))
    sd = load_file(str(bad / "model.safetensors"))
    sd["trunk.pos"] = torch.zeros(1, 8, 48)
    save_file(sd, str(bad / "model.safetensors"))
    cfg = _cfg(setup, tmp_path, "bad", f"init_from={bad}")
    with pytest.raises(ValueError, match=r"tensor 'trunk\.pos' has shape \(1, 8, 48\) .* but \(1, 8, 32\)"):
        build_finetune_policy(cfg, *_data(cfg), cfg.run_dir)


def test_same_name_robot_with_other_dims_is_an_error(setup, tmp_path):
    clash = _robot(tmp_path, OLD, 5, 3)
    cfg = _cfg(setup, tmp_path, "clash", f"data.root={clash}")
    with pytest.raises(ValueError, match=rf"embodiment '{OLD}' has state/action dims 5/3 .* but 39/4"):
        build_finetune_policy(cfg, *_data(cfg), cfg.run_dir)


def test_missing_or_corrupt_init_from_is_one_line(setup, tmp_path):
    missing = tmp_path / "no_such_ckpt"
    cfg = _cfg(setup, tmp_path, "missing", f"init_from={missing}")
    with pytest.raises(FileNotFoundError, match=str(missing)) as err:
        train(cfg)
    assert "\n" not in str(err.value)
    corrupt = tmp_path / "corrupt"
    shutil.copytree(setup["ckpt"], corrupt, ignore=shutil.ignore_patterns("train_state"))
    (corrupt / "model.safetensors").write_bytes(b"\0garbage" * 10)
    # a training checkpoint's manifest catches it first (its sha256 / size) ...
    with pytest.raises(ValueError, match=f"init_from: checkpoint file {corrupt}/model.safetensors is torn") as err:
        train(_cfg(setup, tmp_path, "corrupt", f"init_from={corrupt}"))
    assert "\n" not in str(err.value)
    (corrupt / "manifest.json").unlink()  # ... and an export (no manifest) is caught by the reader
    with pytest.raises(ValueError, match=f"init_from: corrupt checkpoint file {corrupt}") as err:
        train(_cfg(setup, tmp_path, "corrupt", f"init_from={corrupt}"))
    assert "\n" not in str(err.value)
    (corrupt / "config.yaml").unlink()
    with pytest.raises(FileNotFoundError, match="lacks config.yaml"):
        train(_cfg(setup, tmp_path, "corrupt2", f"init_from={corrupt}"))
    # a run dir stands for its newest checkpoint
    cfg = _cfg(setup, tmp_path, "from_run", f"init_from={setup['ckpt'].parent.parent}")
    build_finetune_policy(cfg, *_data(cfg), cfg.run_dir)
    assert _report(cfg.run_dir)["init_from"] == str(setup["ckpt"].resolve())


def test_finetune_config_errors_name_the_key():
    with pytest.raises(ConfigError, match=r"^config key 'finetune\.mode': must be one of"):
        load_config(DEBUG, ["finetune.mode=head"])
    with pytest.raises(ConfigError, match=r"^config key 'finetune\.mode': 'adapters' .* needs init_from"):
        load_config(DEBUG, ["finetune.mode=adapters"])
    with pytest.raises(ConfigError, match=r"'finetune\.lora_rank'"):
        load_config(DEBUG, ["finetune.lora_rank=0"])
    with pytest.raises(ConfigError, match=r"'finetune\.pretrained_lr_scale': must be in \(0, 1\]"):
        load_config(DEBUG, ["finetune.pretrained_lr_scale=0"])
    with pytest.raises(ConfigError, match=r"'finetune\.adapter_init': .* needs init_from"):
        load_config(DEBUG, ["finetune.adapter_init=sawyer_metaworld"])
    with pytest.raises(ConfigError, match=r"'data\.generate\.source'"):
        load_config(DEBUG, ["data.generate.source=nosuchsource"])


def test_adapters_mode_without_a_new_robot_has_nothing_to_train(setup, debug_data, tmp_path):
    cfg = _cfg(setup, tmp_path, "same_robot", f"data.root={debug_data}", "finetune.mode=adapters")
    with pytest.raises(ConfigError, match="'finetune.mode': 'adapters' leaves nothing to train"):
        build_finetune_policy(cfg, *_data(cfg), cfg.run_dir)


def _tiny_repo_config(name: str, setup, scene, tmp_path, *extra: str):
    """A repo fine-tune config on the test checkpoint: one generated 1-subtask OGBench episode, one step."""
    meta = yaml.safe_load((setup["ckpt"] / "config.yaml").read_text())["policy"]
    return load_config(REPO / "configs" / name, [
        f"init_from={setup['ckpt']}", f"data.root={scene}", "data.generate.episodes=1",
        "data.generate.options.subtasks_per_episode=1", "data.generate.workers=1", f"run_root={tmp_path / 'runs'}",
        "logger=none", "eval.after_train=false", "train.steps=1", "data.num_workers=0", "data.shuffle_buffer=50",
        "train.warmup_steps=1", f"policy.obs_horizon={meta['obs_horizon']}",
        f"policy.action_horizon={meta['action_horizon']}", f"policy.action_exec={meta['action_exec']}",
        f"policy.dit.size={meta['dit']['size']}", *extra])


def test_repo_finetune_config_and_ogbench_generation(setup, tmp_path):
    """configs/finetune_new_robot.yaml loads; its OGBench generate block works (1 tiny episode, 1 step)."""
    cfg = load_config(REPO / "configs" / "finetune_new_robot.yaml")
    assert cfg.init_from == "runs/mt10_default/checkpoints/last" and cfg.finetune.mode == "full"
    assert cfg.data.generate.source == "ogbench" and cfg.eval.suite == "ogbench-scene"
    small = _tiny_repo_config("finetune_new_robot.yaml", setup, tmp_path / "scene", tmp_path, "train.batch_size=4")
    train(small)
    policy = Policy.from_pretrained(latest_checkpoint(small.run_dir))
    assert policy.embodiment_names == [OLD, "ur5e_ogbench_scene"]
    assert policy.predict_action_chunk({"state": torch.zeros(1, 2, 40)}, ["open the drawer"],
                                       embodiment="ur5e_ogbench_scene").shape == (1, 8, 5)


def test_cotrain_config_generates_its_new_robot_source(setup, debug_data, tmp_path):
    """configs/finetune_new_robot_cotrain.yaml: data.root is generated although data.sources is set (it is one
    of them), and the fine-tune batches hold both robots."""
    cfg = load_config(REPO / "configs" / "finetune_new_robot_cotrain.yaml")
    assert cfg.finetune.mode == "full" and [s.path for s in cfg.data.sources] == ["data/scene_small", "data/mt10"]
    scene = tmp_path / "scene"
    small = _tiny_repo_config("finetune_new_robot_cotrain.yaml", setup, scene, tmp_path, "train.batch_size=8",
                              f"data.sources=[{{path: {scene}, weight: 0.5}}, {{path: {debug_data}, weight: 0.5}}]")
    train(small)
    assert (scene / "manifest.json").is_file()
    rep = _report(small.run_dir)
    assert rep["embodiments"]["in_data"] == ["ur5e_ogbench_scene", OLD] and rep["embodiments"]["new"] == \
        ["ur5e_ogbench_scene"]
    assert any(k.startswith(f"adapters.{OLD}.") for k in rep["trainable"]["tensors"])  # replayed: it trains
