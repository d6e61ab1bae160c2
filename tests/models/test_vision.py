"""timm vision encoders: shapes, local pretrained weights, the offline hub error, freezing, LoRA, gradients."""

from __future__ import annotations

import socket

import numpy as np
import pytest
import timm
import torch
from omegaconf import OmegaConf
from PIL import Image
from safetensors.torch import save_file

from dit_policy.models.vision import (
    VisionConfig,
    VisionEncoder,
    build_backbone,
    count_trainable,
    last_stage,
)

pytestmark = pytest.mark.usefixtures("one_thread")

D, TO, B = 16, 2, 2
TINY = {"test_resnet": 64, "test_vit": 32}  # tiny timm models and the image side used for them


def _cfg(model: str = "test_resnet", **kw) -> VisionConfig:
    kw.setdefault("image_size", TINY.get(model, 32))
    kw.setdefault("cameras", ["front"])
    return VisionConfig(model=model, **kw)


def _images(cams: list[str], size: int, uint8: bool = False) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    out = {}
    for c in cams:
        x = torch.rand(B, TO, 3, size, size, generator=g)
        out[c] = (x * 255).to(torch.uint8) if uint8 else x
    return out


def _step(module: torch.nn.Module, enc: VisionEncoder, images: dict[str, torch.Tensor]) -> set[str]:
    """One Adam step on every parameter of `module` (frozen ones get no grad and must stay put); returns the
    names of `module` parameters that got a non-zero gradient."""
    opt = torch.optim.Adam(module.parameters(), lr=1e-2)
    tokens, pooled = enc(images)
    (tokens.square().mean() + pooled.square().mean()).backward()
    moved = {n for n, p in module.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0}
    opt.step()
    opt.zero_grad()
    return moved


def _snapshot(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def _patches(model: str, size: int) -> int:
    m = timm.create_model(model, num_classes=0, global_pool="", **({"img_size": size} if "vit" in model else {}))
    out = m.eval()(torch.zeros(1, 3, size, size))
    return out.shape[1] - m.num_prefix_tokens if out.ndim == 3 else out.shape[2] * out.shape[3]


# ---- shapes ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("model", list(TINY))
@pytest.mark.parametrize("shared", [True, False])
@pytest.mark.parametrize("cams", [["front"], ["front", "wrist"]])
def test_shapes(model, shared, cams):
    size = TINY[model]
    enc = VisionEncoder(_cfg(model, cameras=cams, shared=shared), D, TO)
    assert len(enc.backbones) == (1 if shared else len(cams))
    tokens, pooled = enc(_images(cams, size))
    p = _patches(model, size)
    assert enc.num_patches == p
    assert tokens.shape == (B, len(cams) * TO * p, D) and enc.num_tokens == tokens.shape[1]
    assert pooled.shape == (B, D)
    assert torch.isfinite(tokens).all() and torch.isfinite(pooled).all()


@pytest.mark.parametrize("model,size", [("resnet18", 32), ("vit_tiny_patch16_224", 32)])
def test_shapes_real_models(model, size):
    enc = VisionEncoder(_cfg(model, image_size=size, cameras=["a", "b"]), D, TO).eval()
    tokens, pooled = enc(_images(["a", "b"], size))
    assert tokens.shape == (B, 2 * TO * _patches(model, size), D) and pooled.shape == (B, D)


def test_uint8_and_float_inputs_agree():
    enc = VisionEncoder(_cfg(norm="batch"), D, TO).eval()
    u8 = _images(["front"], 64, uint8=True)
    with torch.no_grad():
        a, _ = enc(u8)
        b, _ = enc({"front": u8["front"].float() / 255})
    torch.testing.assert_close(a, b, rtol=0, atol=0)  # the same ops: x.float() / 255


def _pil_resize(images: torch.Tensor, size: int) -> torch.Tensor:
    """(B, To, 3, H, W) uint8 -> (B, To, 3, size, size) uint8 by PIL's antialiased bilinear resize."""
    frames = [Image.fromarray(f.permute(1, 2, 0).numpy()).resize((size, size), Image.BILINEAR)
              for f in images.flatten(0, 1)]
    out = torch.from_numpy(np.stack([np.asarray(f) for f in frames])).permute(0, 3, 1, 2)  # (B*To, 3, s, s)
    return out.unflatten(0, images.shape[:2]).contiguous()


def test_resize_agrees_with_a_reference_resize():
    """Frames of another size are resized to image_size like PIL's antialiased bilinear resize does it."""
    enc = VisionEncoder(_cfg(norm="batch"), D, TO).eval()
    big = _images(["front"], 96, uint8=True)["front"]  # (B, To, 3, 96, 96), resized to image_size=64
    ref = _pil_resize(big, 64)
    with torch.no_grad():
        pixels = (enc._pixels("front", big) * enc.std + enc.mean) * 255  # (B*To, 3, 64, 64), un-normalized
        err = (pixels - ref.flatten(0, 1).float()).abs()
        assert err.max() <= 1.5 and err.mean() < 0.5, (err.max(), err.mean())  # PIL rounds to uint8: <= 1 here
        c, _ = enc({"front": big})
        d, _ = enc({"front": ref})
    torch.testing.assert_close(c, d, rtol=0, atol=1e-3)  # measured 2.5e-4 (tokens ~0.07 on average)


def test_bad_inputs():
    enc = VisionEncoder(_cfg(cameras=["front", "wrist"]), D, TO)
    with pytest.raises(ValueError, match="wrist"):
        enc(_images(["front"], 64))
    with pytest.raises(ValueError, match="obs_horizon"):
        enc({c: torch.rand(B, TO + 1, 3, 64, 64) for c in ("front", "wrist")})
    with pytest.raises(ValueError, match="cameras"):
        VisionEncoder(_cfg(cameras=[]), D, TO)


def test_config_validation_and_omegaconf():
    for bad, key in [({"freeze": "half"}, "freeze"), ({"norm": "layer"}, "norm"), ({"model": "no_such_net"}, "model"),
                     ({"lora_rank": 4, "freeze": "all"}, "lora_rank"), ({"cameras": ["a", "a"]}, "cameras")]:
        with pytest.raises(ValueError, match=f"policy.vision.{key}"):
            VisionConfig(**bad)
    base = OmegaConf.structured(VisionConfig)
    for value, want in [("true", "true"), ("False", "false"), ("/w/r18.safetensors", "/w/r18.safetensors")]:
        cfg = OmegaConf.to_object(OmegaConf.merge(base, OmegaConf.from_dotlist([f"pretrained={value}"])))
        assert isinstance(cfg, VisionConfig) and cfg.pretrained == want
    assert VisionConfig(pretrained=True).pretrained == "true" and not VisionConfig().enabled


# ---- pretrained weights --------------------------------------------------------------------------------
def _perturbed_state(model: str, **kw) -> dict[str, torch.Tensor]:
    """A full timm model's state_dict, head included (the file a user downloads), every float tensor moved."""
    torch.manual_seed(1)
    net = timm.create_model(model, **kw)
    return {k: (v + torch.randn_like(v) if v.is_floating_point() else v + 3).contiguous()
            for k, v in net.state_dict().items()}


@pytest.mark.parametrize("norm", ["batch", "frozen"])
def test_pretrained_local_file_resnet(tmp_path, norm):
    state = _perturbed_state("test_resnet")
    assert "fc.weight" in state  # a classifier head the backbone does not have: tolerated
    path = tmp_path / "w.safetensors"
    save_file(state, str(path))
    own = build_backbone(_cfg(pretrained=str(path), norm=norm)).state_dict()
    assert own and all(k in state for k in own)
    for k, v in own.items():
        torch.testing.assert_close(v, state[k], rtol=0, atol=0, msg=k)  # exact: loaded from the file


def test_pretrained_local_file_vit_and_pos_embed_resample(tmp_path):
    state = _perturbed_state("test_vit", img_size=32)
    path = tmp_path / "vit.safetensors"
    save_file(state, str(path))
    own = build_backbone(_cfg("test_vit", pretrained=str(path))).state_dict()
    for k, v in own.items():
        torch.testing.assert_close(v, state[k], rtol=0, atol=0, msg=k)  # exact: loaded from the file
    # the same file at another image size: pos_embed is resampled to the new grid, everything else exact
    bigger = build_backbone(_cfg("test_vit", pretrained=str(path), image_size=64)).state_dict()
    assert bigger["pos_embed"].shape == (1, 1 + 16, 64) and state["pos_embed"].shape == (1, 1 + 4, 64)
    # exact: loaded, not resampled
    torch.testing.assert_close(bigger["blocks.0.attn.qkv.weight"], state["blocks.0.attn.qkv.weight"], rtol=0, atol=0)


def test_pretrained_bad_files(tmp_path):
    state = _perturbed_state("test_resnet")
    wrong = dict(state, **{"layer1.0.conv1.weight": torch.zeros(3, 3, 1, 1)})
    save_file(wrong, str(tmp_path / "wrong.safetensors"))
    with pytest.raises(ValueError, match=r"mismatched \[layer1\.0\.conv1\.weight \(3, 3, 1, 1\) vs model"):
        build_backbone(_cfg(pretrained=str(tmp_path / "wrong.safetensors")))
    extra = dict(state, **{"extra.weight": torch.zeros(2)})
    missing = {k: v for k, v in extra.items() if not k.startswith("layer4.")}
    save_file(missing, str(tmp_path / "missing.safetensors"))
    with pytest.raises(ValueError, match=r"missing \[layer4\..*unexpected \[extra\.weight\]"):
        build_backbone(_cfg(pretrained=str(tmp_path / "missing.safetensors")))
    absent = tmp_path / "nope" / "r18.safetensors"
    with pytest.raises(FileNotFoundError, match="nope/r18.safetensors"):
        build_backbone(_cfg(pretrained=str(absent)))
    (tmp_path / "w.pth").write_bytes(b"x")
    with pytest.raises(ValueError, match="safetensors"):
        build_backbone(_cfg(pretrained=str(tmp_path / "w.pth")))


def test_pretrained_hub_unreachable(monkeypatch, tmp_path):
    import huggingface_hub.constants as hf_constants

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setattr(hf_constants, "HF_HUB_OFFLINE", True)  # read once at import: patch the constant too
    monkeypatch.setattr(hf_constants, "HF_HUB_CACHE", str(tmp_path))  # an empty cache, whatever this machine has
    attempts: list = []  # offline means the error comes at once: no DNS lookup, no connection, no retries

    def no_network(*args, **kwargs):
        attempts.append(args)
        raise OSError("network disabled by the test")

    monkeypatch.setattr(socket, "getaddrinfo", no_network)
    monkeypatch.setattr(socket.socket, "connect", no_network)
    with pytest.raises(OSError, match=r"hub is unreachable.*policy\.vision\.pretrained=/path/to/weights\.safetensors"):
        build_backbone(_cfg(pretrained="true"))
    assert attempts == []


# ---- what trains -----------------------------------------------------------------------------------------
def _trainable_names(module: torch.nn.Module) -> set[str]:
    return {n for n, p in module.named_parameters() if p.requires_grad}


@pytest.mark.parametrize("model", list(TINY))
@pytest.mark.parametrize("freeze", ["none", "all", "all_but_last_stage"])
def test_freeze_modes(model, freeze):
    enc = VisionEncoder(_cfg(model, freeze=freeze, norm="batch"), D, TO)
    bb = enc.backbones["shared"]
    names = {n for n, _ in bb.named_parameters()}
    trainable = _trainable_names(bb)
    if freeze == "none":
        assert trainable == names and count_trainable(bb) == sum(p.numel() for p in bb.parameters())
    elif freeze == "all":
        assert count_trainable(bb) == 0 and not bb.training
    else:
        stage = last_stage(bb)
        tail = ("layer4.",) if model == "test_resnet" else (f"{stage}.", "norm.")
        assert stage == ("layer4" if model == "test_resnet" else "blocks.5")
        assert trainable == {n for n in names if n.startswith(tail)} and trainable
        assert any(n.startswith(f"{stage}.") for n in trainable)
    before = _snapshot(bb)
    moved = {n.removeprefix("backbones.shared.") for n in _step(enc, enc, _images(["front"], TINY[model]))}
    after = bb.state_dict()
    assert (moved & names) <= trainable and bool(moved & names) == (freeze != "all")
    for n in names:  # (timm zero-inits each resnet block's last BN, so the conv before it gets no grad yet)
        assert torch.equal(before[n], after[n]) == (n not in moved), n
    for n, v in before.items():  # frozen BatchNorm layers keep their running statistics too
        if n.endswith("running_mean"):
            owner = n[: -len("running_mean")] + "weight"
            assert torch.equal(v, after[n]) == (owner not in trainable), n


def test_freeze_all_stays_eval_and_gradients_skip_backbone():
    enc = VisionEncoder(_cfg(freeze="all"), D, TO).train()
    assert enc.training and enc.proj.training and not enc.backbones["shared"].training
    tokens, _ = enc(_images(["front"], 64))
    tokens.sum().backward()
    assert all(p.grad is None for p in enc.backbones["shared"].parameters())
    assert enc.proj.weight.grad is not None


@pytest.mark.parametrize("model", list(TINY))
def test_lora(model):
    torch.manual_seed(0)
    enc = VisionEncoder(_cfg(model, lora_rank=4), D, TO).eval()  # eval: a deterministic before/after
    bb = enc.backbones["shared"]
    trainable = _trainable_names(bb)
    assert trainable and all("lora_" in n for n in trainable)
    assert count_trainable(bb) < 0.5 * sum(p.numel() for p in bb.parameters())
    images = _images(["front"], TINY[model])
    with torch.no_grad():
        out0, _ = enc(images)
    base0 = {k: v for k, v in _snapshot(bb).items() if "lora_" not in k}
    assert _step(bb, enc, images)  # only the backbone trains: its output must change
    with torch.no_grad():
        out1, _ = enc(images)
    assert not torch.allclose(out0, out1)
    after = bb.state_dict()
    for k, v in base0.items():
        torch.testing.assert_close(after[k], v, rtol=0, atol=0, msg=k)  # exact: frozen under LoRA


@pytest.mark.parametrize("shared", [True, False])
def test_gradients_reach_projection_and_embeddings(shared):
    cams = ["front", "wrist"]
    enc = VisionEncoder(_cfg(cameras=cams, shared=shared), D, TO)
    tokens, pooled = enc(_images(cams, 64))
    (tokens.square().mean() + pooled.square().mean()).backward()
    for name in ("proj.weight", "cam_emb", "time_emb", "pos_emb", "pool.0.weight"):
        grad = enc.get_parameter(name).grad
        assert grad is not None and grad.abs().sum() > 0, name
    assert (enc.cam_emb.grad.abs().sum(1) > 0).all() and (enc.time_emb.grad.abs().sum(1) > 0).all()
    for cam, bb in enc.backbones.items():  # every backbone (shared or per camera) gets a gradient
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in bb.parameters()), cam
