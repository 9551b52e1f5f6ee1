"""Unit tests of jaxkart.models: shapes, causality, padding invariance, decoding, overfitting."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from jaxkart import episode_store, models
from tests.conftest import random_batch, tiny_config, write_synthetic_store


class Tiny:
    """A tiny config with its model, variables and jitted functions, compiled once per module.

    Variables are initial, except that the BatchNorm running statistics were moved off (0, 1) by
    two train-mode passes, so that eval mode does not hide what the statistics do.
    """

    def __init__(self, **overrides):
        self.cfg = tiny_config(**overrides)
        self.model = models.DecisionTransformer(self.cfg)
        self.predict = jax.jit(functools.partial(self.model.apply, train=False))
        self.train_apply = jax.jit(lambda v, b, rng: self.model.apply(
            v, b, train=True, mutable=["batch_stats"], rngs={"dropout": rng}))
        self.init_variables = models.init_variables(self.cfg, jax.random.key(0))
        variables = self.init_variables
        for i in range(2):
            _, updates = self.train_apply(variables, random_batch(self.cfg, 2, 8, seed=100 + i),
                                          jax.random.key(i))
            variables = {**variables, **updates}
        self.variables = variables


@pytest.fixture(scope="module")
def tiny_set():
    """get(name) -> Tiny: "rgb" = tiny_config(), "frozen" = frozen encoder, grayscale."""
    cache = {}

    def get(name):
        if name not in cache:
            cache[name] = Tiny() if name == "rgb" else Tiny(frozen_encoder=True, grayscale=True)
        return cache[name]
    return get


@pytest.fixture(scope="module")
def tiny(tiny_set):
    t = tiny_set("rgb")
    return t.cfg, t.model, t.variables, t.predict


@pytest.fixture(scope="module")
def gray_autoencoder():
    cfg = tiny_config(grayscale=True)
    return cfg, models.AutoEncoder(cfg), models.init_autoencoder_variables(cfg, jax.random.key(1))


def to_np(tree):
    return jax.tree_util.tree_map(np.asarray, tree)


# -- shapes ----------------------------------------------------------------------------------

@pytest.mark.parametrize("grayscale", [False, True])
def test_paper_sized_shapes(grayscale):
    """Shapes of the paper-sized encoder, autoencoder and DT (traced, not compiled)."""
    cfg = models.default_model_config()
    cfg.grayscale = grayscale
    images = jax.ShapeDtypeStruct((5, 96, 128, 3), jnp.uint8)
    key = jax.random.key(0)
    enc = models.Encoder(cfg)
    enc_vars = jax.eval_shape(lambda x: enc.init(key, x, train=False), images)
    assert jax.eval_shape(lambda v, x: enc.apply(v, x, train=False), enc_vars, images).shape == (
        5, 128)
    assert enc_vars["params"]["stem_conv"]["kernel"].shape == (7, 7, 1 if grayscale else 3, 16)
    assert enc_vars["params"]["dense"]["kernel"].shape == (3 * 4 * 128, 128)
    ae = models.AutoEncoder(cfg)
    ae_vars = jax.eval_shape(lambda x: ae.init(key, x, train=False), images)
    rec = jax.eval_shape(lambda v, x: ae.apply(v, x, train=False), ae_vars, images)
    assert rec.shape == (5, 96, 128, 1 if grayscale else 3) and rec.dtype == jnp.float32


@pytest.mark.parametrize("frozen", [False, True])
def test_paper_sized_dt_shapes(frozen):
    cfg = models.default_model_config()
    cfg.frozen_encoder = frozen
    model = models.DecisionTransformer(cfg)
    batch = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype),
                                   models.dummy_batch(cfg, 2, 7))
    assert ("image_embeddings" in batch) == frozen and ("images" in batch) != frozen
    variables = jax.eval_shape(lambda: models.init_variables(cfg, jax.random.key(0)))
    assert set(variables) == {"params", "batch_stats"}
    assert ("encoder" in variables["params"]) != frozen
    out = jax.eval_shape(lambda v, b: model.apply(v, b, train=False), variables, batch)
    assert set(out) == {"steer", "acceleration", "drift_logit", "brake_logit"}
    assert all(o.shape == (2, 7) and o.dtype == jnp.float32 for o in out.values())


def test_tiny_outputs_ranges(tiny):
    cfg, _, variables, predict = tiny
    out = to_np(predict(variables, random_batch(cfg, 2, 8)))
    assert all(o.shape == (2, 8) and np.all(np.isfinite(o)) for o in out.values())
    assert np.all(np.abs(out["steer"]) <= 1)
    assert np.all((out["acceleration"] >= 0) & (out["acceleration"] <= 1))


def test_autoencoder_runs_and_encode_images_matches(gray_autoencoder):
    cfg, ae, ae_vars = gray_autoencoder
    images = np.random.default_rng(0).integers(0, 256, (4, *cfg.image_shape), dtype=np.uint8)
    rec, updates = jax.jit(lambda v, x: ae.apply(v, x, train=True, mutable=["batch_stats"]))(
        ae_vars, images)
    assert rec.shape == (4, 32, 32, 1) and np.all((rec >= 0) & (rec <= 1))
    assert models.to_model_input(images, True).shape == rec.shape
    assert set(updates["batch_stats"]) == {"encoder", "decoder"}
    encode = jax.jit(functools.partial(models.encode_images, config=cfg))
    emb = encode(ae_vars, images.reshape(2, 2, *cfg.image_shape))
    assert emb.shape == (2, 2, cfg.image_embed_dim)
    direct = jax.jit(functools.partial(ae.apply, method=models.AutoEncoder.encode))(ae_vars, images)
    np.testing.assert_allclose(np.asarray(emb).reshape(4, -1), direct, rtol=1e-5, atol=1e-6)


def test_frozen_encoder_with_images_equals_embeddings(tiny_set, gray_autoencoder):
    """Frozen DT: feeding images (policy path) = feeding encode_images(...) (training path)."""
    frozen = tiny_set("frozen")
    cfg, _, ae_vars = gray_autoencoder
    assert "encoder" not in frozen.variables["params"]
    batch = random_batch(tiny_config(), 2, 8)
    merged = {k: {**frozen.variables[k], "encoder": ae_vars[k]["encoder"]} for k in ae_vars}
    from_images = frozen.predict(merged, batch)
    encode = jax.jit(functools.partial(models.encode_images, config=cfg))
    emb_batch = dict(batch, image_embeddings=encode(ae_vars, batch["images"]))
    del emb_batch["images"]
    from_emb = frozen.predict(frozen.variables, emb_batch)
    for k in from_emb:
        np.testing.assert_allclose(from_images[k], from_emb[k], rtol=1e-5, atol=1e-6)


# -- causality -------------------------------------------------------------------------------

def perturb_step(batch, t, keys, seed=1):
    rng = np.random.default_rng(seed)
    out = {k: np.array(v) for k, v in batch.items()}
    for key in keys:
        noise = rng.normal(0, 5, out[key][:, t].shape)
        if key == "images":
            out[key][:, t] = rng.integers(0, 256, out[key][:, t].shape, dtype=np.uint8)
        else:
            out[key][:, t] = out[key][:, t] + noise.astype(np.float32)
    return out


@pytest.mark.parametrize("key", ["images", "velocity", "rotation", "returns_to_go", "actions"])
def test_causal(tiny, key):
    """Changing step t+1's inputs changes no prediction at steps <= t (eval mode)."""
    cfg, _, variables, predict = tiny
    batch = random_batch(cfg, 2, 8)
    t = 4
    base = to_np(predict(variables, batch))
    changed = to_np(predict(variables, perturb_step(batch, t + 1, [key])))
    for name in base:
        np.testing.assert_allclose(changed[name][:, : t + 1], base[name][:, : t + 1], atol=1e-6)
    # ... but do change the later ones (at initialisation the effect is small, but not zero).
    assert any(np.max(np.abs(changed[n][:, t + 1:] - base[n][:, t + 1:])) > 0 for n in base)


def test_action_read_before_the_action_token(tiny):
    """a_t comes after s_t: changing a_t leaves the prediction at t unchanged, but not at t+1."""
    cfg, _, variables, predict = tiny
    batch = random_batch(cfg, 2, 8)
    base = to_np(predict(variables, batch))
    changed = to_np(predict(variables, perturb_step(batch, 3, ["actions"])))
    np.testing.assert_allclose(changed["steer"][:, :4], base["steer"][:, :4], atol=1e-6)
    assert np.max(np.abs(changed["steer"][:, 4] - base["steer"][:, 4])) > 0
    # Inputs at step t itself (image, rtg) do change the prediction at t.
    for key in ["images", "returns_to_go"]:
        changed = to_np(predict(variables, perturb_step(batch, 3, [key])))
        assert np.max(np.abs(changed["steer"][:, 3] - base["steer"][:, 3])) > 0, key


def test_unpredicted_action_inputs_are_fixed(tiny):
    """With fixed_action_inputs, the data's brake (not predicted) is replaced by its fixed value."""
    cfg, _, variables, predict = tiny
    batch = random_batch(cfg, 2, 8)
    flipped = dict(batch, actions=batch["actions"].copy())
    flipped["actions"][..., 3] = 1 - flipped["actions"][..., 3]
    base, changed = to_np(predict(variables, batch)), to_np(predict(variables, flipped))
    for name in base:
        np.testing.assert_array_equal(base[name], changed[name])


def test_hidden_action_inputs_are_not_seen(tiny):
    """hidden_action_inputs=("drift",): same parameters, outputs independent of past drift
    (a predicted action), still dependent on past steer."""
    cfg, model, variables, predict = tiny
    assert "drift" in cfg.predict
    batch = random_batch(cfg, 2, 8)
    def flip(column):
        out = dict(batch, actions=batch["actions"].copy())
        out["actions"][..., column] = 1 - out["actions"][..., column]
        return out
    base = to_np(predict(variables, batch))
    assert not np.allclose(base["drift_logit"], to_np(predict(variables, flip(2)))["drift_logit"])
    hidden = models.DecisionTransformer(tiny_config(hidden_action_inputs=("drift",)))
    apply = lambda b: to_np(hidden.apply(variables, b, train=False))  # noqa: E731
    for name, value in apply(batch).items():
        np.testing.assert_array_equal(value, apply(flip(2))[name])
    assert not np.allclose(apply(batch)["steer"], apply(flip(0))["steer"])


def test_behaviour_cloning_ignores_returns_to_go(tiny):
    """condition_on_return=False: same parameters, outputs independent of returns-to-go."""
    cfg, model, variables, predict = tiny
    batch = random_batch(cfg, 2, 8)
    other = dict(batch, returns_to_go=batch["returns_to_go"] * 3.0 + 40.0)
    base, changed = to_np(predict(variables, batch)), to_np(predict(variables, other))
    assert not np.allclose(base["steer"], changed["steer"])  # the DT is return-conditioned
    bc_cfg = tiny_config(condition_on_return=False)
    bc_model = models.DecisionTransformer(bc_cfg)
    assert jax.tree_util.tree_structure(models.init_variables(bc_cfg, jax.random.key(0))) == (
        jax.tree_util.tree_structure(variables))
    bc_base = to_np(bc_model.apply(variables, batch, train=False))
    bc_changed = to_np(bc_model.apply(variables, other, train=False))
    zero = to_np(predict(variables, dict(batch, returns_to_go=np.zeros_like(
        batch["returns_to_go"]))))
    for name in bc_base:
        np.testing.assert_array_equal(bc_base[name], bc_changed[name])
        np.testing.assert_allclose(bc_base[name], zero[name], rtol=1e-6, atol=1e-6)


# -- the kart state's frame ------------------------------------------------------------------

def quaternion_matrix(q):
    """The rotation matrix of a unit quaternion (x, y, z, w), written out (numpy)."""
    x, y, z, w = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def yaw(angle):
    """(matrix, quaternion x, y, z, w) of a turn by `angle` about the world vertical (y)."""
    c, s = np.cos(angle), np.sin(angle)
    return (np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
            np.array([0, np.sin(angle / 2), 0, np.cos(angle / 2)]))


def quaternion_product(a, b):
    (ax, ay, az, aw), (bx, by, bz, bw) = a, b
    return np.array([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz])


def test_kart_frame_state_is_the_inverse_rotation_and_has_no_heading():
    rng = np.random.default_rng(3)
    q = rng.normal(size=(6, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    v = rng.normal(0, 10, (6, 3))
    kart_v, up = models.kart_frame_state(jnp.asarray(v, jnp.float32),
                                         jnp.asarray(q * 3.0, jnp.float32))  # any norm
    for i in range(6):
        m = quaternion_matrix(q[i])
        np.testing.assert_allclose(np.asarray(kart_v[i]), m.T @ v[i], rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(np.asarray(up[i, :3]), m.T @ np.array(models.UP), atol=1e-5)
    assert np.all(np.asarray(up[:, 3]) == 0)
    # The world turned about the vertical (velocity and rotation alike), the quaternion's sign
    # flipped: the same kart-frame state. A turn about another axis does change it (the control).
    for angle in (0.4, np.pi / 2, 3.0):
        turn, turn_q = yaw(angle)
        turned_q = np.stack([-quaternion_product(turn_q, qi) for qi in q])
        again = models.kart_frame_state(jnp.asarray(v @ turn.T, jnp.float32),
                                        jnp.asarray(turned_q, jnp.float32))
        np.testing.assert_allclose(np.asarray(again[0]), np.asarray(kart_v), atol=1e-4)
        np.testing.assert_allclose(np.asarray(again[1]), np.asarray(up), atol=1e-5)
    roll_q = np.array([np.sin(0.2), 0, 0, np.cos(0.2)])
    rolled = models.kart_frame_state(jnp.asarray(v, jnp.float32), jnp.asarray(
        np.stack([quaternion_product(roll_q, qi) for qi in q]), jnp.float32))
    assert not np.allclose(np.asarray(rolled[1]), np.asarray(up), atol=1e-2)


@pytest.mark.parametrize("frame", ["world", "kart"])
def test_a_kart_frame_dt_acts_alike_on_a_track_turned_about_the_vertical(frame):
    cfg = tiny_config(state_frame=frame)
    model = models.DecisionTransformer(cfg)
    variables = models.init_variables(cfg, jax.random.key(2))
    batch = random_batch(cfg, 2, 6, seed=4)
    q = batch["rotation"] / np.linalg.norm(batch["rotation"], axis=-1, keepdims=True)
    turn, turn_q = yaw(1.1)
    turned = dict(batch, velocity=(batch["velocity"] @ turn.T).astype(np.float32),
                  rotation=np.apply_along_axis(lambda qi: quaternion_product(turn_q, qi), -1,
                                               q).astype(np.float32))
    base = to_np(model.apply(variables, dict(batch, rotation=q.astype(np.float32)), train=False))
    after = to_np(model.apply(variables, turned, train=False))
    same = np.allclose(base["steer"], after["steer"], atol=1e-5)
    assert same == (frame == "kart")  # the world-frame DT (the paper's) sees the heading


def test_an_unknown_state_frame_is_one_clear_error():
    cfg = tiny_config(state_frame="camera")
    with pytest.raises(ValueError, match="model.state_frame='camera': use one of world, kart"):
        models.init_variables(cfg, jax.random.key(0))


# -- padding ---------------------------------------------------------------------------------

def padded_batch(cfg, seed=0):
    """b=2, t=8: row 0 padded at the end (5 real steps), row 1 left-padded (6 real steps)."""
    batch = random_batch(cfg, 2, 8, seed=seed)
    batch["mask"] = np.array([[1] * 5 + [0] * 3, [0] * 2 + [1] * 6], bool)
    return batch


def scramble_padding(batch, seed=7):
    rng = np.random.default_rng(seed)
    pad = ~batch["mask"]
    out = {}
    for key, value in batch.items():
        if key == "mask":
            out[key] = value
            continue
        noise = (rng.integers(0, 256, value.shape, dtype=np.uint8) if value.dtype == np.uint8
                 else rng.integers(0, 50, value.shape).astype(value.dtype) if key == "timesteps"
                 else (rng.normal(0, 100, value.shape)).astype(value.dtype))
        where = pad.reshape(pad.shape + (1,) * (value.ndim - 2))
        out[key] = np.where(where, noise, value)
    return out


@pytest.mark.parametrize("name", ["rgb", "frozen"])
def test_padding_invariance_train_mode(tiny_set, name):
    """Padded inputs change neither the real predictions nor the updated batch_stats."""
    tiny = tiny_set(name)
    variables = tiny.init_variables
    batch = padded_batch(tiny.cfg)
    out_a, stats_a = to_np(tiny.train_apply(variables, batch, jax.random.key(3)))
    out_b, stats_b = to_np(tiny.train_apply(variables, scramble_padding(batch), jax.random.key(3)))
    mask = batch["mask"]
    for name in out_a:
        np.testing.assert_allclose(out_a[name][mask], out_b[name][mask], rtol=1e-5, atol=1e-6)
    flat_a = jax.tree_util.tree_leaves_with_path(stats_a)
    flat_b = jax.tree_util.tree_leaves(stats_b)
    assert len(flat_a) == len(flat_b) >= 3 * 2
    for (path, a), b in zip(flat_a, flat_b, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6, err_msg=jax.tree_util.keystr(path))
    # The statistics moved to exactly those of the real steps (checked for velocity's BatchNorm).
    params = variables["params"]["velocity_feature"]["dense"]
    features = np.maximum(batch["velocity"][mask] @ params["kernel"] + params["bias"], 0)
    old = variables["batch_stats"]["velocity_feature"]["bn"]
    new = stats_a["batch_stats"]["velocity_feature"]["bn"]
    np.testing.assert_allclose(new["mean"], 0.9 * old["mean"] + 0.1 * features.mean(0),
                               rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(new["var"], 0.9 * old["var"] + 0.1 * features.var(0),
                               rtol=1e-3, atol=1e-4)


def test_padding_invariance_eval_mode(tiny):
    cfg, _, variables, predict = tiny
    batch = padded_batch(cfg)
    a = to_np(predict(variables, batch))
    b = to_np(predict(variables, scramble_padding(batch)))
    for name in a:
        np.testing.assert_allclose(a[name][batch["mask"]], b[name][batch["mask"]], atol=1e-6)
        assert np.all(np.isfinite(b[name]))


# -- incremental decoding --------------------------------------------------------------------

def test_decode_step_equals_full_forward(tiny):
    """Token-by-token decoding with the kv cache reproduces __call__ (eval) at every step."""
    cfg, model, variables, predict = tiny
    t = 7
    batch = random_batch(cfg, 2, t)
    full = to_np(predict(variables, batch))
    embed = jax.jit(functools.partial(model.apply, train=False,
                                      method=models.DecisionTransformer.embed_states))
    states = embed(variables, batch)
    decode = jax.jit(functools.partial(model.apply, method=models.DecisionTransformer.decode_step))
    cache = models.init_cache(cfg, batch_size=2, max_steps=10)
    zeros = np.zeros((2, 4), np.float32)
    for step in range(t):
        prev = batch["actions"][:, step - 1] if step else zeros
        prev_t = batch["timesteps"][:, max(step - 1, 0)]
        out, cache = decode(variables, states[:, step], batch["returns_to_go"][:, step],
                            batch["timesteps"][:, step], prev, prev_t, cache, jnp.int32(step))
        for name in full:
            np.testing.assert_allclose(out[name], full[name][:, step], rtol=1e-5, atol=1e-5,
                                       err_msg=f"{name} at step {step}")


# -- learning --------------------------------------------------------------------------------

def masked_action_loss(out, batch):
    """MSE steer + MSE acceleration + BCE drift over the real steps."""
    mask = batch["mask"].astype(jnp.float32)
    a = batch["actions"]
    per_step = ((out["steer"] - a[..., 0]) ** 2 + (out["acceleration"] - a[..., 1]) ** 2
                + optax.sigmoid_binary_cross_entropy(out["drift_logit"], a[..., 2]))
    return jnp.sum(per_step * mask) / jnp.sum(mask)


def store_batch(store_dir, cfg, t):
    """The episodes of a store as one end-padded batch [num_episodes, t]."""
    episodes = list(episode_store.EpisodeStore(store_dir))
    b = len(episodes)
    batch = {k: np.zeros((b, t, *v.shape[2:]), v.dtype)
             for k, v in random_batch(cfg, b, t).items()}
    for i, ep in enumerate(episodes):
        n = min(len(ep), t)
        for key in ["images", "velocity", "rotation", "actions", "returns_to_go"]:
            batch[key][i, :n] = ep.array(key)[:n]
        batch["timesteps"][i, :n] = np.arange(n)
        batch["mask"][i, :n] = True
    return batch


def test_overfits_tiny_dataset(tmp_path):
    """A tiny DT memorises the actions of 4 short synthetic episodes (train mode, adam)."""
    cfg = tiny_config(dropout=0.0)
    store = write_synthetic_store(tmp_path / "store", num_episodes=4, min_steps=10,
                                  max_steps=12, image_shape=cfg.image_shape)
    batch = store_batch(store, cfg, t=12)
    model = models.DecisionTransformer(cfg)
    variables = models.init_variables(cfg, jax.random.key(0))
    tx = optax.adam(3e-3)
    params, stats = variables["params"], variables["batch_stats"]
    opt_state = tx.init(params)

    @jax.jit
    def train_step(params, stats, opt_state, batch):
        def loss_fn(params):
            out, updates = model.apply({"params": params, "batch_stats": stats}, batch,
                                       train=True, mutable=["batch_stats"])
            return masked_action_loss(out, batch), updates["batch_stats"]
        (loss, stats), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), stats, opt_state, loss

    losses = []
    for _ in range(200):
        params, stats, opt_state, loss = train_step(params, stats, opt_state, batch)
        losses.append(float(loss))
    assert losses[-1] < 0.05 < losses[0], (losses[0], losses[-1])
    eval_out = jax.jit(functools.partial(model.apply, train=False))(
        {"params": params, "batch_stats": stats}, batch)
    assert float(masked_action_loss(eval_out, batch)) < 0.3


def test_last_only_equals_the_full_forward_at_the_last_step(tiny):
    cfg, model, variables, _ = tiny
    batch = padded_batch(cfg, seed=3)
    batch["mask"][0] = True  # row 0 real to the end; row 1 left-padded
    states = model.apply(variables, batch, train=False, method=model.embed_states)
    full = model.apply(variables, states, batch, train=False, method=model.predict_from_states)
    last = model.apply(variables, states, batch, train=False, last_only=True,
                       method=model.predict_from_states)
    for name in full:
        assert last[name].shape == (2, 1)
        np.testing.assert_allclose(np.asarray(last[name])[:, 0], np.asarray(full[name])[:, -1],
                                   rtol=1e-5, atol=1e-6)
        assert not np.allclose(np.asarray(full[name])[:, -1], np.asarray(full[name])[:, -2])
