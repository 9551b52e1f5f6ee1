"""The PyTorch reference for the train-step throughput benchmark: TransformerKart as published.

    python -m jaxkart.bench.torch_reference --batch 1 --time 600 --repeats 5           # trained
    python -m jaxkart.bench.torch_reference --frozen --batch 1 --time 600 --repeats 5  # frozen

The bench's torch part (`python -m jaxkart.bench --parts train,torch`) runs it beside jaxkart's.

The model is the reference system (docs: reference-system.md, "Model") at the paper's sizes, in
PyTorch with Hugging Face's `DecisionTransformerModel`, trained the way its code trains it:

    image uint8 [B*T, 96, 128, 3] -> /255 - 0.5, NCHW -> CNN encoder -> 128 -> Linear+ReLU+BN ┐
    velocity [B, T, 3]                                     ->          Linear+ReLU+BN        ├ 384
    rotation [B, T, 4]                                     ->          Linear+ReLU+BN        ┘
    -> DecisionTransformerModel(state_dim 384, act_dim 4, hidden 128, 3 layers, 1 head, MLP 512,
       ReLU, dropout 0.1, max_ep_len 2000, n_positions 6144, action_tanh off)
    -> action_preds (read from the state token) [B, T, 4]: steer = tanh, acceleration = sigmoid,
       drift and brake logits
    loss = MSE(steer) + MSE(acceleration) + BCE-with-logits(drift) + BCE-with-logits(brake)
    step = zero_grad, forward, loss, backward, clip_grad_norm_(1.0), AdamW(lr 1e-4).step()

With `frozen` the input is precomputed image embeddings [B, T, 128] and no CNN runs. `size`
"tiny" shrinks every width as configs/default.py's tiny_model does (for quick checks).
Returns-to-go are fed unscaled, as in the reference. Every train step runs on one batch of
fixed random inputs, drawn like the bench's train part's (`jaxkart.bench.train.random_batch`),
in `model.train()` (dropout and batch statistics on), as in real training.

Trainable parameters differ from jaxkart's Flax DT by design, by exactly `hf_extra_params()`
(836,225 at the paper's sizes): HF's GPT-2 keeps a token embedding `wte` (vocab_size 1, unused)
and a position table `wpe` (n_positions x hidden; every position id is 0, so only row 0 is used,
yet AdamW updates and decays all of it), and the DT has `predict_state` and `predict_return`
heads that the loss never reads. Everything else matches parameter for parameter.

Needs the `torch` extra (`pip install -e .[torch]`); `available()` says whether it is there.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
from collections.abc import Mapping
from time import perf_counter
from typing import Any

import numpy as np

try:
    import torch
    from torch import nn
    from torch.nn import functional as F
except ImportError:  # the torch extra is not installed; see available()
    torch = None
    nn = None
    F = None

try:
    import transformers
except ImportError:
    transformers = None

IMAGE_SHAPE = (96, 128, 3)  # (H, W, C) of the uint8 frames
# The reference system's sizes (paper and code): the CNN's channels (stem, then one stride-2
# residual block per arrow), the encoder's output, each state feature, and the HF DT's config.
SIZES = {
    "paper": {
        "encoder_channels": (16, 32, 64, 128), "image_embed_dim": 128, "feature_dim": 128,
        "dt": {"hidden_size": 128, "n_layer": 3, "n_head": 1, "n_inner": 512},
    },
    # configs/default.py: tiny_model (python -m jaxkart.bench --short), same structure.
    "tiny": {
        "encoder_channels": (4, 8, 8, 8), "image_embed_dim": 16, "feature_dim": 16,
        "dt": {"hidden_size": 32, "n_layer": 1, "n_head": 1, "n_inner": 64},
    },
}
DT_CONFIG = {  # DecisionTransformerConfig keywords shared by every size
    "act_dim": 4, "activation_function": "relu", "resid_pdrop": 0.1, "embd_pdrop": 0.1,
    "attn_pdrop": 0.1, "max_ep_len": 2000, "n_positions": 6144, "action_tanh": False,
}
LEARNING_RATE = 1e-4  # AdamW (torch's default weight decay 0.01, on every parameter)
GRAD_CLIP_NORM = 1.0  # clip_grad_norm_: one global norm over all gradients


def available() -> str | None:
    """None if torch and transformers import, else a one-line reason."""
    missing = [name for name, module in (("torch", torch), ("transformers", transformers))
               if module is None]
    if missing:
        return (f"{' and '.join(missing)} not installed: pip install -e '.[torch]' "
                "(torch==2.13.0 is the CPU build)")
    return None


def _require() -> None:
    reason = available()
    if reason is not None:
        raise ImportError(reason)


def dt_config(size: str = "paper") -> dict[str, Any]:
    """The DecisionTransformerConfig keywords of `size` ("paper" or "tiny")."""
    if size not in SIZES:
        raise ValueError(f"size must be one of {sorted(SIZES)}, not {size!r}")
    return {**DT_CONFIG, **SIZES[size]["dt"], "state_dim": 3 * SIZES[size]["feature_dim"]}


def hf_extra_params(size: str = "paper") -> int:
    """Trainable parameters HF's DecisionTransformerModel has and jaxkart's Flax DT has not.

    GPT-2's `wte` (vocab_size 1 x hidden) and `wpe` (n_positions x hidden), `predict_state`
    (hidden -> state_dim) and `predict_return` (hidden -> 1); 836,225 at the paper's sizes.
    """
    c = dt_config(size)
    hidden, vocab = c["hidden_size"], 1  # vocab_size: DecisionTransformerConfig's default
    return (vocab * hidden + c["n_positions"] * hidden
            + hidden * c["state_dim"] + c["state_dim"] + hidden + 1)


def _conv_bn(c_in: int, c_out: int, kernel: int, stride: int, padding: int) -> list:
    return [nn.Conv2d(c_in, c_out, kernel, stride=stride, padding=padding, bias=False),
            nn.BatchNorm2d(c_out)]


if torch is not None:

    class ResidualBlock(nn.Module):
        """Three 3x3 conv+BN+ReLU (stride 2 on the middle one) plus a 1x1 stride-2 conv+BN
        shortcut: [N, C_in, H, W] -> [N, C_out, ceil(H/2), ceil(W/2)]."""

        def __init__(self, c_in: int, c_out: int):
            super().__init__()
            layers = []
            for i, stride in enumerate((1, 2, 1)):
                layers += [*_conv_bn(c_in if i == 0 else c_out, c_out, 3, stride, 1), nn.ReLU()]
            self.body = nn.Sequential(*layers)
            self.shortcut = nn.Sequential(*_conv_bn(c_in, c_out, 1, 2, 0))

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.body(x) + self.shortcut(x)

    class Encoder(nn.Module):
        """The reference CNN: uint8 [N, 96, 128, 3] -> [N, 128].

        x / 255 - 0.5 (as jaxkart), NCHW; 7x7 stride-4 conv + BN + ReLU (24x32x16), residual
        blocks 16 -> 32 -> 64 -> 128 (3x4x128), flatten (1536), Linear, ReLU.
        """

        def __init__(self, channels: tuple[int, ...], embed_dim: int,
                     image_shape: tuple[int, int, int] = IMAGE_SHAPE):
            super().__init__()
            h, w, c = image_shape
            self.stem = nn.Sequential(*_conv_bn(c, channels[0], 7, 4, 3), nn.ReLU())
            pairs = zip(channels[:-1], channels[1:], strict=True)
            self.blocks = nn.Sequential(*[ResidualBlock(a, b) for a, b in pairs])
            h, w = -(-h // 4), -(-w // 4)
            for _ in channels[1:]:
                h, w = -(-h // 2), -(-w // 2)
            self.dense = nn.Linear(h * w * channels[-1], embed_dim)

        def forward(self, images: torch.Tensor) -> torch.Tensor:
            x = images.permute(0, 3, 1, 2).float() / 255.0 - 0.5
            x = self.blocks(self.stem(x))
            return F.relu(self.dense(x.flatten(1)))

    class FeatureEmbed(nn.Module):
        """Linear + ReLU + BatchNorm1d over [B, T, in] -> [B, T, features] (stats over B*T)."""

        def __init__(self, in_features: int, features: int):
            super().__init__()
            self.dense = nn.Linear(in_features, features)
            self.bn = nn.BatchNorm1d(features)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            b, t, _ = x.shape
            return self.bn(F.relu(self.dense(x)).reshape(b * t, -1)).reshape(b, t, -1)

    class TorchDT(nn.Module):
        """State embedding (encoder unless frozen) + HF DecisionTransformerModel + action outputs.

        size: "paper" or "tiny" (SIZES). forward(batch) with batch tensors: images uint8
        [B, T, 96, 128, 3] (or image_embeddings float32 [B, T, image_embed_dim] when frozen),
        velocity [B, T, 3], rotation [B, T, 4], actions [B, T, 4], returns_to_go [B, T, 1],
        timesteps int64 [B, T], attention_mask [B, T]; returns {"steer", "acceleration",
        "drift_logit", "brake_logit"}, each [B, T].
        """

        def __init__(self, frozen: bool = False, size: str = "paper",
                     attn_implementation: str | None = None):
            super().__init__()
            sizes, config = SIZES[size], dt_config(size)
            self.frozen = frozen
            self.encoder = (None if frozen else
                            Encoder(sizes["encoder_channels"], sizes["image_embed_dim"]))
            self.image_feature = FeatureEmbed(sizes["image_embed_dim"], sizes["feature_dim"])
            self.velocity_feature = FeatureEmbed(3, sizes["feature_dim"])
            self.rotation_feature = FeatureEmbed(4, sizes["feature_dim"])
            # No text tokens: GPT-2's bos/eos ids (50256) lie outside vocab_size 1 (HF warns).
            config = transformers.DecisionTransformerConfig(
                bos_token_id=None, eos_token_id=None, **config)
            if attn_implementation is not None:
                config._attn_implementation = attn_implementation
            self.dt = transformers.DecisionTransformerModel(config)

        def forward(self, batch: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
            if self.frozen:
                image_emb = batch["image_embeddings"]
            else:
                images = batch["images"]
                b, t = images.shape[:2]
                image_emb = self.encoder(images.reshape(b * t, *images.shape[2:])).reshape(b, t, -1)
            states = torch.cat([self.image_feature(image_emb),
                                self.velocity_feature(batch["velocity"]),
                                self.rotation_feature(batch["rotation"])], dim=-1)
            out = self.dt(states=states, actions=batch["actions"],
                          returns_to_go=batch["returns_to_go"], timesteps=batch["timesteps"],
                          attention_mask=batch["attention_mask"], return_dict=True)
            y = out.action_preds  # predict_action (Linear 128 -> 4) at the state tokens
            return {"steer": torch.tanh(y[..., 0]), "acceleration": torch.sigmoid(y[..., 1]),
                    "drift_logit": y[..., 2], "brake_logit": y[..., 3]}


def loss_fn(outputs: Mapping[str, torch.Tensor], actions: torch.Tensor) -> torch.Tensor:
    """The reference loss: MSE steer + MSE acceleration + BCE-with-logits drift and brake."""
    return (F.mse_loss(outputs["steer"], actions[..., 0])
            + F.mse_loss(outputs["acceleration"], actions[..., 1])
            + F.binary_cross_entropy_with_logits(outputs["drift_logit"], actions[..., 2])
            + F.binary_cross_entropy_with_logits(outputs["brake_logit"], actions[..., 3]))


def random_batch(frozen: bool, batch: int, time: int, seed: int = 0,
                 size: str = "paper") -> dict[str, torch.Tensor]:
    """Fixed random inputs [batch, time], drawn as jaxkart.bench.train.random_batch draws them.

    Velocities ~ N(0, 10), rotations ~ N(0, 1), actions ~ U(0, 1), returns-to-go
    linspace(300, 0) (unscaled), timesteps arange(time), every step real; uint8 images, or
    image embeddings ~ N(0, 1) when frozen.
    """
    _require()
    rng = np.random.default_rng(seed)
    b, t = batch, time
    out = {
        "velocity": rng.normal(0, 10, (b, t, 3)).astype(np.float32),
        "rotation": rng.normal(0, 1, (b, t, 4)).astype(np.float32),
        "actions": rng.uniform(0, 1, (b, t, 4)).astype(np.float32),
        "returns_to_go": np.linspace(300, 0, t, dtype=np.float32)[None, :, None].repeat(b, 0),
        "timesteps": np.arange(t, dtype=np.int64)[None].repeat(b, 0),
        "attention_mask": np.ones((b, t), np.int64),
    }
    if frozen:
        dim = SIZES[size]["image_embed_dim"]
        out["image_embeddings"] = rng.normal(size=(b, t, dim)).astype(np.float32)
    else:
        out["images"] = rng.integers(0, 256, (b, t, *IMAGE_SHAPE), dtype=np.uint8)
    return {k: torch.from_numpy(v) for k, v in out.items()}


def trainable_params(model: nn.Module) -> int:
    """The number of parameters with requires_grad."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def make_trainer(frozen: bool, seed: int = 0, lr: float = LEARNING_RATE,
                 attn_implementation: str | None = None, size: str = "paper"):
    """(model in train mode, AdamW optimizer, step) where step(batch) -> loss (float).

    step = zero_grad, forward, loss, backward, clip_grad_norm_(GRAD_CLIP_NORM), optimizer step.
    """
    _require()
    torch.manual_seed(seed)
    model = TorchDT(frozen, size, attn_implementation)
    model.train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=lr)
    params = [p for p in model.parameters() if p.requires_grad]

    def step(batch: Mapping[str, torch.Tensor]) -> float:
        optimizer.zero_grad(set_to_none=True)
        loss = loss_fn(model(batch), batch["actions"])
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, GRAD_CLIP_NORM)
        optimizer.step()
        return loss.item()

    return model, optimizer, step


def bench_torch_train(frozen: bool, batch: int, time: int, repeats: int, warmup: int = 2,
                      threads: int | None = None, size: str = "paper",
                      attn_implementation: str | None = None, seed: int = 0) -> dict:
    """Median train-step time of the PyTorch reference on one fixed random batch [batch, time].

    Args:
      frozen: feed cached image embeddings (no CNN) instead of training the encoder end to end.
      batch: episodes per step.
      time: steps per episode (the whole-episode context; tokens = 3 * time).
      repeats: timed steps; the median is reported.
      warmup: untimed steps first.
      threads: torch.set_num_threads (default os.cpu_count()); process-wide.
      size: "paper" (the reference's sizes) or "tiny" (configs/default.py's tiny_model).
      attn_implementation: HF attention kernel ("sdpa", "eager"); None = transformers' default.
      seed: of the model's initialisation and of the random inputs.

    Returns:
      A JSON-serialisable dict: framework, torch_version, transformers_version, encoder, size,
      batch, time, threads, attn_implementation, warmup, step_s_median, step_s_all, steps_per_s,
      timesteps_per_s (batch * time / median), params (trainable), loss (the last step's),
      onednn (whether torch's oneDNN kernels ran: not at the tiny size).
    """
    _require()
    threads = threads or os.cpu_count() or 1
    torch.set_num_threads(threads)
    model, _, step = make_trainer(frozen, seed, attn_implementation=attn_implementation,
                                  size=size)
    inputs = random_batch(frozen, batch, time, seed, size)
    times, loss = [], float("nan")
    # oneDNN's backward at the tiny widths aborts the process ("double free or corruption") on
    # an AVX2 AMD EPYC host (torch 2.13.0+cpu, session 15; the paper's widths train there):
    # "tiny" is a size for quick checks, so it runs on torch's own kernels.
    before = torch.backends.mkldnn.enabled
    onednn = size != "tiny" and before
    torch.backends.mkldnn.enabled = onednn
    try:
        for i in range(warmup + repeats):
            start = perf_counter()
            loss = step(inputs)
            if i >= warmup:
                times.append(perf_counter() - start)
    finally:
        torch.backends.mkldnn.enabled = before
    median = statistics.median(times)
    return {"framework": "pytorch", "torch_version": torch.__version__,
            "transformers_version": transformers.__version__,
            "encoder": "frozen (cached embeddings)" if frozen else "trained end to end",
            "size": size, "batch": batch, "time": time, "threads": threads,
            "attn_implementation": model.dt.config._attn_implementation, "warmup": warmup,
            "step_s_median": round(median, 4), "step_s_all": [round(t, 4) for t in times],
            "steps_per_s": round(1 / median, 3),
            "timesteps_per_s": round(batch * time / median, 1),
            "params": trainable_params(model), "loss": loss, "onednn": onednn}


def part_torch(s) -> dict:
    """The bench's torch part: {mode: bench_torch_train's result} for each of `s.modes`."""
    reason = available()
    if reason is not None:
        raise RuntimeError(reason)
    return {mode: bench_torch_train(frozen=(mode == "frozen"), batch=s.batch, time=s.time,
                                    repeats=s.repeats, warmup=s.warmup, size=s.model)
            for mode in s.modes}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m jaxkart.bench.torch_reference",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--frozen", action="store_true", help="cached image embeddings, no CNN")
    parser.add_argument("--batch", type=int, default=1, help="episodes per step")
    parser.add_argument("--time", type=int, default=600, help="steps per episode (context)")
    parser.add_argument("--repeats", type=int, default=5, help="timed steps (median reported)")
    parser.add_argument("--warmup", type=int, default=2, help="untimed steps first")
    parser.add_argument("--threads", type=int, default=None, help="default: os.cpu_count()")
    parser.add_argument("--size", default="paper", choices=sorted(SIZES), help="model size")
    parser.add_argument("--attn", default=None, help="HF attn_implementation (sdpa, eager)")
    args = parser.parse_args(argv)
    reason = available()
    if reason is not None:
        parser.exit(1, f"bench_torch: {reason}\n")
    print(json.dumps(bench_torch_train(args.frozen, args.batch, args.time, args.repeats,
                                       args.warmup, args.threads, args.size, args.attn)))


if __name__ == "__main__":
    main()
