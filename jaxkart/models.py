"""The networks: image encoder, autoencoder and the Decision Transformer (Flax Linen).

Everything crosses the jit boundary as a pure function, `model.apply(variables, ...)`, with
`variables = {"params": ..., "batch_stats": ...}` and the dropout rng named "dropout".

Data flow of the Decision Transformer, per step t of a [batch, time] batch::

    image_t [H, W, C] uint8 -> Encoder -> 128 -> Dense+ReLU+BatchNorm -> 128 ┐
    velocity_t [3]          ->            Dense+ReLU+BatchNorm        -> 128 ├ concat 384
    rotation_t [4]          ->            Dense+ReLU+BatchNorm        -> 128 ┘ -> Dense -> s_t
    tokens (R_t, s_t, a_t) + timestep embedding(t) -> LayerNorm -> causal pre-LN GPT
    -> hidden at s_t's token -> action head: steer (tanh), acceleration (sigmoid), drift/brake logits

(model.state_frame "kart": velocity_t and rotation_t are first turned into the kart's own frame,
kart_frame_state.)

Padding: `mask` [batch, time] (True = real step) masks every BatchNorm's statistics and the
attention keys, so what lies under the mask changes neither the real steps' predictions nor the
batch statistics. The action a_t is read from the state token s_t, so it never sees a_t.

Incremental decoding (the policy): `DecisionTransformer.decode_step` appends one step's tokens
(a_{t-1}, R_t, s_t) to an explicit key/value cache (`init_cache`) and attends over it. With the
whole episode as context nothing is evicted, so it is exact: it equals `__call__` on the history.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections

from jaxkart import attention as attention_lib
from jaxkart import conv as conv_lib

ACTION_NAMES = ("steer", "acceleration", "drift", "brake")  # order of `actions` [..., 4]
# Logits of masked attention pairs: finite, so a query with no valid key gives no NaN, and
# exp(-1e9 - max) is exactly 0 in float32, so masked keys contribute exactly nothing.
_MASKED_LOGIT = attention_lib.MASKED_LOGIT  # -1e9


def default_model_config() -> ml_collections.ConfigDict:
    """The paper-sized model (TransformerKart's FullModel); presets live in configs/.

    The modules read every field directly: a config saved before a field existed is completed
    by `checkpoints.upgrade_config` where it is loaded.
    """
    c = ml_collections.ConfigDict()
    c.image_shape = (96, 128, 3)  # (H, W, C) of the stored uint8 frames
    c.grayscale = False  # convert RGB -> gray inside the model (data stays RGB on disk)
    c.encoder_channels = (16, 32, 64, 128)  # channel chain: one stride-2 block per arrow (3 blocks)
    c.stem_channels = 16  # channels of the 7x7 stride-4 stem; must equal encoder_channels[0]
    c.image_embed_dim = 128  # size of the encoder's output embedding (and of image_embeddings)
    c.feature_dim = 128  # size of each of the image/velocity/rotation features (concat: 3x)
    c.embed_dim = 128  # transformer width (hidden size)
    c.n_layers = 3  # transformer blocks
    c.n_heads = 1  # attention heads
    c.mlp_dim = 512  # hidden size of each block's MLP
    c.activation = "relu"  # MLP nonlinearity, "relu" (reference HF config) or "gelu"
    c.dropout = 0.1  # dropout on token embeddings, attention weights and residual branches
    c.max_timestep = 2000  # timestep embedding table size; larger timesteps are clipped
    c.context_length = 2000  # steps per sequence: a K window, or >= the longest episode
    # (whole-episode context; the policy then decodes exactly with a kv cache)
    c.rtg_scale = 1.0  # returns-to-go are divided by this before embedding
    c.condition_on_return = True  # False: behaviour cloning (every return-to-go input is zero;
    # same network and parameters, the return token carries no information)
    c.predict = ("steer", "acceleration", "drift")  # predicted actions; the others are fixed
    c.fixed_actions = {"steer": 0.0, "acceleration": 1.0, "drift": 0.0, "brake": 0.0}  # unpredicted
    c.acceleration_threshold = 0.0  # > 0: the executed acceleration is a decision, full (1)
    # where the head's output exceeds it, none (0) elsewhere (the coach's throttle is 0 or 1,
    # and an MSE head fit to it drives at 0.94-0.98 of full); 0: the output as it is
    c.fixed_action_inputs = True  # feed fixed_actions (not the data's) for unpredicted actions'
    # inputs to the action token, as the policy does at evaluation
    c.hidden_action_inputs = ()  # predicted actions whose past values the action tokens do not
    # carry (their fixed_actions value instead), e.g. ("drift",): the DT then decides them from
    # the states and returns, and cannot copy its last drift (the copycat shortcut)
    c.frozen_encoder = False  # the DT takes precomputed `image_embeddings` [B, T, 128]
    c.aim_head = False  # also predict each step's exact aim point (x, y) from its state token,
    # an auxiliary target (loss.weights.aim; the store's aim_points); the policy may then start
    # its drifts by the coach's rule on it (#drift_from_aim=1)
    c.attention_block = 300  # causal self-attention in query blocks of this many tokens
    # (jaxkart.attention: skips the masked half of the products, hand-written backward; same
    # results up to float rounding); 0: plain masked einsum attention
    c.state_frame = "world"  # the kart state's frame: "world" (velocity and rotation as the game
    # gives them, world frame: the paper's) or "kart" (kart_frame_state: the velocity seen from
    # the kart and the world's vertical seen from the kart; a track turned about the vertical
    # gives the same inputs, so the DT cannot tell tracks or places by their compass heading)
    c.conv_impl = "fast"  # encoder/decoder convolutions (jaxkart.conv): "fast" (matmul kernel
    # gradients: same parameters and results up to float rounding, faster backward on CPU) or
    # "xla" (plain lax, = nn.Conv / nn.ConvTranspose)
    return c


STATE_FRAMES = ("world", "kart")
UP = (0.0, 1.0, 0.0)  # the game's world vertical (y)


def rotate_by_inverse(rotation: jax.Array, v: jax.Array) -> jax.Array:
    """v [..., 3] (world frame) seen from a body turned by `rotation` [..., 4] (the game's
    quaternion, x, y, z, w; normalised here, either sign): R(q)^T v."""
    q = rotation / jnp.maximum(jnp.linalg.norm(rotation, axis=-1, keepdims=True), 1e-6)
    u, w = -q[..., :3], q[..., 3:]  # the conjugate: the inverse rotation
    t = 2.0 * jnp.cross(u, v)
    return v + w * t + jnp.cross(u, t)


def kart_frame_state(velocity: jax.Array, rotation: jax.Array) -> tuple[jax.Array, jax.Array]:
    """World-frame velocity [..., 3] and rotation [..., 4] -> (the velocity in the kart's frame
    [..., 3], the world's vertical in the kart's frame and a 0 [..., 4]: its pitch and roll,
    no heading). Unchanged when the world (velocity and rotation alike) turns about the
    vertical, or when the quaternion changes sign."""
    up = jnp.broadcast_to(jnp.asarray(UP, velocity.dtype), velocity.shape)
    return (rotate_by_inverse(rotation, velocity),
            jnp.concatenate([rotate_by_inverse(rotation, up),
                             jnp.zeros_like(velocity[..., :1])], axis=-1))


def to_model_input(images: jax.Array, grayscale: bool) -> jax.Array:
    """uint8 images [..., H, W, 3] -> float32 [..., H, W, C] in [0, 1] (C = 1 if grayscale).

    Also the autoencoder's reconstruction target.
    """
    x = images.astype(jnp.float32) / 255.0
    if grayscale:
        x = x @ jnp.array([0.299, 0.587, 0.114], jnp.float32)  # ITU-R BT.601 luma
        x = x[..., None]
    return x


def _batch_norm(train: bool, name: str | None = None) -> nn.BatchNorm:
    # PyTorch's BatchNorm defaults (momentum 0.1 there = 0.9 here, eps 1e-5).
    return nn.BatchNorm(use_running_average=not train, momentum=0.9, epsilon=1e-5, name=name)


class ResidualBlock(nn.Module):
    """Three 3x3 conv+BN+ReLU (stride 2 on the middle one) plus a 1x1 stride-2 conv+BN shortcut.

    [N, H, W, C_in] -> [N, ceil(H/2), ceil(W/2), features].
    """

    features: int
    transpose: bool = False  # the decoder's mirror: stride-2 transposed convs upsample 2x
    conv_impl: str = "fast"  # jaxkart.conv implementation (the parameters are the same)

    @nn.compact
    def __call__(self, x, *, train: bool, mask=None):
        conv = functools.partial(conv_lib.ConvTranspose2D if self.transpose else conv_lib.Conv2D,
                                 impl=self.conv_impl)
        y = x
        for i, stride in enumerate((1, 2, 1)):
            y = conv(self.features, (3, 3), strides=(stride, stride), padding="SAME",
                     use_bias=False, name=f"conv{i}")(y)
            y = nn.relu(_batch_norm(train, name=f"bn{i}")(y, mask=mask))
        shortcut = conv(self.features, (1, 1), strides=(2, 2), padding="SAME", use_bias=False,
                        name="shortcut_conv")(x)
        shortcut = _batch_norm(train, name="shortcut_bn")(shortcut, mask=mask)
        return y + shortcut


class Encoder(nn.Module):
    """The reference CNN: uint8 images [N, 96, 128, 3] -> embeddings [N, image_embed_dim].

    Pixels are scaled to [0, 1] and centred (x - 0.5); the stem's BatchNorm does the rest. Stem:
    7x7 stride-4 conv + BN + ReLU (96x128 -> 24x32), then one residual block per step of
    `encoder_channels` (16 -> 32 -> 64 -> 128: 3x4x128), flatten (1536), Dense, ReLU.
    `mask` [N] (True = real frame) excludes padding frames from the BatchNorm statistics.
    """

    config: ml_collections.ConfigDict

    @nn.compact
    def __call__(self, images, *, train: bool, mask=None):
        cfg = self.config
        if cfg.encoder_channels[0] != cfg.stem_channels:
            raise ValueError(f"encoder_channels {cfg.encoder_channels} must start with "
                             f"stem_channels {cfg.stem_channels}")
        bn_mask = None if mask is None else mask[:, None, None, None]
        x = to_model_input(images, cfg.grayscale) - 0.5
        impl = cfg.conv_impl
        x = conv_lib.Conv2D(cfg.stem_channels, (7, 7), strides=(4, 4), padding=((3, 3), (3, 3)),
                            use_bias=False, impl=impl, name="stem_conv")(x)
        x = nn.relu(_batch_norm(train, name="stem_bn")(x, mask=bn_mask))
        for i, features in enumerate(cfg.encoder_channels[1:]):
            x = ResidualBlock(features, conv_impl=impl, name=f"block{i}")(x, train=train,
                                                                           mask=bn_mask)
        x = x.reshape(x.shape[0], -1)
        return nn.relu(nn.Dense(cfg.image_embed_dim, name="dense")(x))


def encoder_output_shape(config) -> tuple[int, int, int]:
    """(h, w, c) of the last feature map: 96x128 -> (3, 4, 128) for the reference encoder."""
    h, w, _ = config.image_shape
    h, w = -(-h // 4), -(-w // 4)
    for _ in config.encoder_channels[1:]:
        h, w = -(-h // 2), -(-w // 2)
    return h, w, config.encoder_channels[-1]


class Decoder(nn.Module):
    """Mirror of the Encoder: embeddings [N, 128] -> reconstruction [N, H, W, C] in [0, 1].

    Dense + ReLU to the last feature map (3x4x128), one transposed residual block per step of
    `encoder_channels` reversed (128 -> 64 -> 32 -> 16: 24x32), a 7x7 stride-4 transposed conv
    to C = 3 (1 if grayscale) channels, sigmoid.
    """

    config: ml_collections.ConfigDict

    @nn.compact
    def __call__(self, embeddings, *, train: bool):
        cfg = self.config
        h, w, c = encoder_output_shape(cfg)
        x = nn.relu(nn.Dense(h * w * c, name="dense")(embeddings)).reshape(-1, h, w, c)
        for i, features in enumerate(reversed(cfg.encoder_channels[:-1])):
            x = ResidualBlock(features, transpose=True, conv_impl=cfg.conv_impl,
                              name=f"block{i}")(x, train=train)
        x = conv_lib.ConvTranspose2D(1 if cfg.grayscale else 3, (7, 7), strides=(4, 4),
                                     padding="SAME", impl=cfg.conv_impl, name="head_conv")(x)
        x = x[:, : cfg.image_shape[0], : cfg.image_shape[1]]
        return nn.sigmoid(x)


class AutoEncoder(nn.Module):
    """Encoder + Decoder: uint8 images [N, H, W, 3] -> reconstruction [N, H, W, C] in [0, 1].

    The target of the reconstruction loss is `to_model_input(images, config.grayscale)`.
    The submodule is named "encoder", as in DecisionTransformer, so its variables can be copied
    into the DT: `dt_params["encoder"] = ae_params["encoder"]` (same for batch_stats).
    """

    config: ml_collections.ConfigDict

    def setup(self):
        self.encoder = Encoder(self.config)
        self.decoder = Decoder(self.config)

    def __call__(self, images, train: bool):
        return self.decoder(self.encoder(images, train=train), train=train)

    def encode(self, images, *, train: bool = False):
        return self.encoder(images, train=train)


def encode_images(variables: Mapping, images: jax.Array, *, config) -> jax.Array:
    """Eval-mode image embeddings for the frozen-encoder cache.

    variables: AutoEncoder or DecisionTransformer variables (their "encoder" subtree is used).
    images: uint8 [..., H, W, 3]. Returns float32 [..., image_embed_dim]. Jit it (or `jax.jit(
    functools.partial(encode_images, config=config))`) and feed it chunks of frames.
    """
    enc_vars = {k: v["encoder"] for k, v in variables.items() if "encoder" in v}
    lead = images.shape[:-3]
    flat = images.reshape(-1, *images.shape[-3:])
    out = Encoder(config).apply(enc_vars, flat, train=False)
    return out.reshape(*lead, out.shape[-1])


class FeatureEmbed(nn.Module):
    """Dense + ReLU + BatchNorm over [B, T, in] -> [B, T, features], stats masked by [B, T]."""

    features: int

    @nn.compact
    def __call__(self, x, *, train: bool, mask=None):
        x = nn.relu(nn.Dense(self.features, name="dense")(x))
        return _batch_norm(train, name="bn")(x, mask=None if mask is None else mask[..., None])


_dense_init = nn.initializers.normal(0.02)  # GPT-2's initialisation


class Attention(nn.Module):
    """Multi-head attention; `project` and `attend` are separate so decoding can cache k/v.

    Shapes: x [B, L, D]; q, k, v [B, L, heads, D / heads]; allowed bool [B, 1, Lq, Lk].
    """

    embed_dim: int
    n_heads: int
    dropout: float
    block: int = 0  # > 0: causal self-attention in query blocks (jaxkart.attention)

    def setup(self):
        head_dim = self.embed_dim // self.n_heads
        self.qkv = nn.DenseGeneral((3, self.n_heads, head_dim), kernel_init=_dense_init,
                                   name="qkv")
        self.out = nn.DenseGeneral(self.embed_dim, axis=(-2, -1), kernel_init=_dense_init,
                                   name="out")
        self.attn_dropout = nn.Dropout(self.dropout)

    def project(self, x):
        qkv = self.qkv(x)  # [B, L, 3, heads, head_dim]
        return qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]

    def attend(self, q, k, v, allowed, *, train: bool, cached: bool = False):
        """q [B, Lq, heads, hd]; k, v [B, Lk, heads, hd] -> [B, Lq, D].

        With `cached`, k and v are in the cache's layouts: k [B, heads, hd, Lk] and
        v [B, heads, Lk, hd], the operand layouts of plain matmuls, so that XLA CPU does not
        transpose the whole cache every step.
        """
        if self.block > 0 and not cached and q.shape[1] == k.shape[1]:
            rng = self.make_rng("dropout") if train and self.dropout > 0 else None
            out = attention_lib.blocked_causal_attention(
                q, k, v, allowed, block=self.block, dropout_rate=self.dropout, dropout_rng=rng)
            return self.out(out)
        k_spec, v_spec = ("bhdk", "bhkd") if cached else ("bkhd", "bkhd")
        logits = jnp.einsum(f"bqhd,{k_spec}->bhqk", q, k) / jnp.sqrt(q.shape[-1]).astype(q.dtype)
        logits = jnp.where(allowed, logits, _MASKED_LOGIT)
        weights = self.attn_dropout(jax.nn.softmax(logits, axis=-1), deterministic=not train)
        # Contract into [B, heads, Lq, hd] and transpose the small result: asking einsum for
        # [B, Lq, heads, hd] directly made XLA CPU's dot ~13x slower over a 6001-slot cache.
        out = jnp.einsum(f"bhqk,{v_spec}->bhqd", weights, v)
        return self.out(jnp.transpose(out, (0, 2, 1, 3)))


class TransformerBlock(nn.Module):
    """GPT-2 pre-LN block: x + attn(LN(x)), then x + MLP(LN(x)). x [B, L, D]."""

    config: ml_collections.ConfigDict

    def setup(self):
        cfg = self.config
        self.ln_attn = nn.LayerNorm(epsilon=1e-5)
        self.attention = Attention(cfg.embed_dim, cfg.n_heads, cfg.dropout,
                                   int(cfg.attention_block))
        self.ln_mlp = nn.LayerNorm(epsilon=1e-5)
        self.mlp_in = nn.Dense(cfg.mlp_dim, kernel_init=_dense_init)
        self.mlp_out = nn.Dense(cfg.embed_dim, kernel_init=_dense_init)
        self.resid_dropout = nn.Dropout(cfg.dropout)

    def _mlp(self, x, train):
        act = {"relu": nn.relu, "gelu": nn.gelu}[self.config.activation]
        y = self.mlp_out(act(self.mlp_in(self.ln_mlp(x))))
        return x + self.resid_dropout(y, deterministic=not train)

    def __call__(self, x, allowed, *, train: bool):
        q, k, v = self.attention.project(self.ln_attn(x))
        y = self.attention.attend(q, k, v, allowed, train=train)
        x = x + self.resid_dropout(y, deterministic=not train)
        return self._mlp(x, train)

    def last_query(self, x, allowed, index: int):
        """Eval-mode block output at token `index` only (keys/values from all of x [B, L, D]).

        Equals `__call__(x, allowed, train=False)[:, index:index + 1]` for less compute: the
        last block of a K-window policy step needs only the newest state token's output.
        """
        q, k, v = self.attention.project(self.ln_attn(x))
        y = self.attention.attend(q[:, index:index + 1], k, v, allowed[:, :, index:index + 1],
                                  train=False)
        return self._mlp(x[:, index:index + 1] + y, False)

    def decode(self, x, cache, start, allowed):
        """Eval-mode block over new tokens x [B, n, D] written at cache slots start..start+n-1.

        cache: this block's {"key": [B, heads, head_dim, S], "value": [B, heads, S, head_dim]}
        (updated in place when the caller donates it); allowed: [B, 1, n, S]. Returns (x, cache).
        """
        q, k, v = self.attention.project(self.ln_attn(x))
        key = jnp.transpose(k, (0, 2, 3, 1)).astype(cache["key"].dtype)  # [B, heads, hd, n]
        value = jnp.transpose(v, (0, 2, 1, 3)).astype(cache["value"].dtype)  # [B, heads, n, hd]
        cache = {"key": jax.lax.dynamic_update_slice(cache["key"], key, (0, 0, 0, start)),
                 "value": jax.lax.dynamic_update_slice(cache["value"], value, (0, 0, start, 0))}
        y = self.attention.attend(q, cache["key"], cache["value"], allowed, train=False,
                                  cached=True)
        return self._mlp(x + y, False), cache


def init_cache(config, batch_size: int, max_steps: int, dtype=jnp.float32) -> list[dict]:
    """An empty key/value cache for `decode_step` over up to `max_steps` steps.

    One {"key": [B, heads, head_dim, S], "value": [B, heads, S, head_dim]} per block, with
    S = 3 * max_steps + 1:
    step t's tokens (a_{t-1}, R_t, s_t) occupy slots 3t, 3t+1, 3t+2 (slot 0 holds a dummy a_{-1}
    that is never attended to). Separate per-layer arrays in this layout let XLA CPU update them
    in place and attend without transposing (one stacked [L, B, S, heads, hd] array was ~10x
    slower per step).
    """
    head_dim = config.embed_dim // config.n_heads
    b, h, s = batch_size, config.n_heads, 3 * max_steps + 1
    return [{"key": jnp.zeros((b, h, head_dim, s), dtype),
             "value": jnp.zeros((b, h, s, head_dim), dtype)} for _ in range(config.n_layers)]


class DecisionTransformer(nn.Module):
    """Decision Transformer over (return-to-go, state, action) tokens; see the module docstring.

    `__call__(batch, *, train) -> outputs`, with batch:
      images          uint8   [B, T, H, W, 3]  (or image_embeddings float32 [B, T, 128] when
                                                config.frozen_encoder)
      velocity        float32 [B, T, 3]
      rotation        float32 [B, T, 4]
      actions         float32 [B, T, 4]  (steer, acceleration, drift, brake) = a_t
      returns_to_go   float32 [B, T]
      timesteps       int32   [B, T]
      mask            bool    [B, T]     True = real step; padding anywhere (start or end)
    and outputs (predictions of a_t from the tokens up to s_t): steer (tanh), acceleration
    (sigmoid), drift_logit, brake_logit, each float32 [B, T]; with config.aim_head also aim
    float32 [B, T, 2] (the exact aim point of step t, tanh).

    With frozen_encoder, the model has no encoder variables of its own: training feeds
    `image_embeddings`. Given `images` instead (the policy), it encodes them in eval mode with an
    "encoder" subtree that must then be present in the variables (the frozen autoencoder's).
    """

    config: ml_collections.ConfigDict

    def setup(self):
        cfg = self.config
        self.encoder = Encoder(cfg)
        self.image_feature = FeatureEmbed(cfg.feature_dim)
        self.velocity_feature = FeatureEmbed(cfg.feature_dim)
        self.rotation_feature = FeatureEmbed(cfg.feature_dim)
        self.state_embed = nn.Dense(cfg.embed_dim, kernel_init=_dense_init)
        self.rtg_embed = nn.Dense(cfg.embed_dim, kernel_init=_dense_init)
        self.action_embed = nn.Dense(cfg.embed_dim, kernel_init=_dense_init)
        self.timestep_embed = nn.Embed(cfg.max_timestep, cfg.embed_dim, embedding_init=_dense_init)
        self.embed_ln = nn.LayerNorm(epsilon=1e-5)
        self.embed_dropout = nn.Dropout(cfg.dropout)
        self.blocks = [TransformerBlock(cfg, name=f"block{i}") for i in range(cfg.n_layers)]
        self.final_ln = nn.LayerNorm(epsilon=1e-5)
        self.action_head = nn.Dense(len(ACTION_NAMES), kernel_init=_dense_init)
        if cfg.aim_head:
            self.aim_head = nn.Dense(2, kernel_init=_dense_init)

    # -- state embeddings --------------------------------------------------------------------

    def image_embeddings(self, images, mask, *, train: bool):
        """uint8 [B, T, H, W, 3] -> [B, T, image_embed_dim]; BatchNorm stats masked by [B, T]."""
        b, t = images.shape[:2]
        flat = images.reshape(b * t, *images.shape[2:])
        if self.config.frozen_encoder:
            out = jax.lax.stop_gradient(self.encoder(flat, train=False))
        else:
            out = self.encoder(flat, train=train, mask=mask.reshape(b * t))
        return out.reshape(b, t, -1)

    def embed_states(self, batch, *, train: bool):
        """Per-step state embeddings s_t [B, T, embed_dim] (no timestep embedding yet).

        batch: images or image_embeddings, velocity, rotation, mask (see the class docstring).
        Cacheable per step in eval mode: s_t depends only on step t's observation.
        """
        mask = batch["mask"]
        if self.config.frozen_encoder and "image_embeddings" in batch:
            image_emb = batch["image_embeddings"]
        else:
            image_emb = self.image_embeddings(batch["images"], mask, train=train)
        velocity, rotation = batch["velocity"], batch["rotation"]
        if self.config.state_frame not in STATE_FRAMES:
            raise ValueError(f"model.state_frame={self.config.state_frame!r}: use one of "
                             f"{', '.join(STATE_FRAMES)}")
        if self.config.state_frame == "kart":
            velocity, rotation = kart_frame_state(velocity, rotation)
        features = jnp.concatenate([
            self.image_feature(image_emb, train=train, mask=mask),
            self.velocity_feature(velocity, train=train, mask=mask),
            self.rotation_feature(rotation, train=train, mask=mask),
        ], axis=-1)
        return self.state_embed(features)

    # -- tokens ------------------------------------------------------------------------------

    def action_inputs(self, actions):
        """actions [..., 4] with unpredicted (if fixed_action_inputs) and hidden_action_inputs
        actions replaced by their fixed values."""
        cfg = self.config
        hidden = tuple(cfg.hidden_action_inputs)
        if not cfg.fixed_action_inputs and not hidden:
            return actions
        seen = jnp.array([(name in cfg.predict or not cfg.fixed_action_inputs)
                          and name not in hidden for name in ACTION_NAMES])
        fixed = jnp.array([cfg.fixed_actions[name] for name in ACTION_NAMES], jnp.float32)
        return jnp.where(seen, actions, fixed)

    def _time(self, timesteps):
        return self.timestep_embed(jnp.clip(timesteps, 0, self.config.max_timestep - 1))

    def _rtg_tokens(self, returns_to_go, timesteps):
        if not self.config.condition_on_return:  # behaviour cloning: R_t carries
            returns_to_go = jnp.zeros_like(returns_to_go)  # nothing, the network is unchanged
        rtg = (returns_to_go / self.config.rtg_scale)[..., None].astype(jnp.float32)
        return self.rtg_embed(rtg) + self._time(timesteps)

    def _action_tokens(self, actions, timesteps):
        return self.action_embed(self.action_inputs(actions)) + self._time(timesteps)

    def _outputs(self, hidden):
        """Hidden states of state tokens [..., D] -> the four action outputs [...] (and with
        aim_head the aim point [..., 2], tanh)."""
        hidden = self.final_ln(hidden)
        y = self.action_head(hidden)
        out = {"steer": jnp.tanh(y[..., 0]), "acceleration": nn.sigmoid(y[..., 1]),
               "drift_logit": y[..., 2], "brake_logit": y[..., 3]}
        if self.config.aim_head:
            out["aim"] = jnp.tanh(self.aim_head(hidden))
        return out

    # -- training forward --------------------------------------------------------------------

    def predict_from_states(self, states, batch, *, train: bool, last_only: bool = False):
        """The transformer over state embeddings [B, T, D] and batch's rtg/actions/timesteps/mask.

        Returns the outputs dict of `__call__`, each [B, T]; with `last_only` (eval mode) only
        the last step's, each [B, 1], and the last block computes nothing else.
        """
        b, t, d = states.shape
        time = self._time(batch["timesteps"])
        tokens = jnp.stack([
            self._rtg_tokens(batch["returns_to_go"], batch["timesteps"]),
            states + time,
            self._action_tokens(batch["actions"], batch["timesteps"]),
        ], axis=2).reshape(b, 3 * t, d)  # (R_0, s_0, a_0, R_1, ...)
        x = self.embed_dropout(self.embed_ln(tokens), deterministic=not train)
        valid = jnp.repeat(batch["mask"].astype(bool), 3, axis=1)  # [B, 3T]
        causal = jnp.tril(jnp.ones((3 * t, 3 * t), bool))
        allowed = causal[None, None] & valid[:, None, None, :]
        if last_only:
            if train:
                raise ValueError("last_only is for eval mode")
            for block in self.blocks[:-1]:
                x = block(x, allowed, train=False)
            return self._outputs(self.blocks[-1].last_query(x, allowed, 3 * t - 2))  # s_{T-1}
        for block in self.blocks:
            x = block(x, allowed, train=train)
        return self._outputs(x.reshape(b, t, 3, d)[:, :, 1])

    def __call__(self, batch, *, train: bool):
        return self.predict_from_states(self.embed_states(batch, train=train), batch, train=train)

    # -- incremental decoding (eval mode) ----------------------------------------------------

    def decode_step(self, states, returns_to_go, timesteps, prev_actions, prev_timesteps, cache,
                    step):
        """Appends step `step`'s tokens (a_{step-1}, R_step, s_step) to `cache` and predicts a_step.

        states [B, D] (from `embed_states` in eval mode); returns_to_go [B]; timesteps [B] int;
        prev_actions [B, 4] and prev_timesteps [B]: a_{step-1} and its timestep (ignored at
        step 0); cache from `init_cache`; step: int32 scalar, the number of steps already in the
        cache. Returns (outputs dict of [B], updated cache). Exact: the outputs equal `__call__`
        (eval mode) on the whole history at its last step.
        """
        b, d = states.shape
        tokens = jnp.stack([
            self._action_tokens(prev_actions, prev_timesteps),
            self._rtg_tokens(returns_to_go, timesteps),
            states + self._time(timesteps),
        ], axis=1)  # [B, 3, D]
        x = self.embed_ln(tokens)
        start = 3 * step
        slots = jnp.arange(cache[0]["value"].shape[2])
        query_slots = start + jnp.arange(3)
        # Key slot j is visible from query slot q if 1 <= j <= q (slot 0: the dummy a_{-1}).
        allowed = (slots[None, :] <= query_slots[:, None]) & (slots[None, :] >= 1)
        allowed = jnp.broadcast_to(allowed[None, None], (b, 1, 3, slots.shape[0]))
        new_cache = []
        for block, layer_cache in zip(self.blocks, cache, strict=True):
            x, layer_cache = block.decode(x, layer_cache, start, allowed)
            new_cache.append(layer_cache)
        return self._outputs(x[:, 2]), new_cache


def _compile_and_run_init(init_fn, *args):
    """Runs a one-off initialisation function, compiled with little optimisation on CPU.

    XLA CPU spends ~20 s optimising the random-number code of an init (even for a tiny model);
    at optimisation level 0 it takes a few seconds, and an init runs once.
    """
    if any(isinstance(a, jax.core.Tracer) for a in args):  # under jit / eval_shape
        return init_fn(*args)
    options = {"xla_backend_optimization_level": 0} if jax.default_backend() == "cpu" else None
    return jax.jit(init_fn).lower(*args).compile(compiler_options=options)(*args)


def init_variables(config, rng: jax.Array, batch_size: int = 1, time: int = 2) -> dict:
    """Initial DT variables {"params", "batch_stats"} from a dummy batch [batch_size, time]."""
    model = DecisionTransformer(config)
    batch = dummy_batch(config, batch_size, time)
    return _compile_and_run_init(
        lambda rng: model.init({"params": rng, "dropout": rng}, batch, train=False), rng)


def init_autoencoder_variables(config, rng: jax.Array, batch_size: int = 1) -> dict:
    """Initial AutoEncoder variables {"params", "batch_stats"}."""
    images = jnp.zeros((batch_size, *config.image_shape), jnp.uint8)
    return _compile_and_run_init(
        lambda rng: AutoEncoder(config).init(rng, images, train=False), rng)


def dummy_batch(config, batch_size: int, time: int) -> dict:
    """A zero batch of the DT's input structure and dtypes, [batch_size, time]."""
    b, t = batch_size, time
    batch = {
        "velocity": jnp.zeros((b, t, 3), jnp.float32),
        "rotation": jnp.zeros((b, t, 4), jnp.float32),
        "actions": jnp.zeros((b, t, len(ACTION_NAMES)), jnp.float32),
        "returns_to_go": jnp.zeros((b, t), jnp.float32),
        "timesteps": jnp.zeros((b, t), jnp.int32),
        "mask": jnp.ones((b, t), bool),
    }
    if config.frozen_encoder:
        batch["image_embeddings"] = jnp.zeros((b, t, config.image_embed_dim), jnp.float32)
    else:
        batch["images"] = jnp.zeros((b, t, *config.image_shape), jnp.uint8)
    return batch
