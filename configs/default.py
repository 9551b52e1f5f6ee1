"""The tiny default config: every field of a training run, sized for a laptop and the tests.

    python train.py --config configs/default.py --workdir runs/tiny --config.data.store=data/episodes

The paper's configs (autoencoder.py, nodrift.py, drift.py, full.py) start from this one and set
the paper's model and schedule; `:runlocal` on them shrinks them back to these sizes.
"""

import ml_collections

from jaxkart import models


def tiny_model(model: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """Shrinks a model config to a few thousand parameters (same structure, fast on CPU)."""
    model.encoder_channels = (4, 8, 8, 8)
    model.stem_channels = 4
    model.image_embed_dim = 16
    model.feature_dim = 16
    model.embed_dim = 32
    model.n_layers = 1
    model.n_heads = 1
    model.mlp_dim = 64
    model.context_length = 32
    return model


def get_config(arg=None):
    del arg  # the default is already tiny
    config = ml_collections.ConfigDict()
    config.task = "dt"  # jaxkart.tasks: "dt" (Decision Transformer; behaviour cloning is a DT
    # with model.condition_on_return=False), "autoencoder" (encoder pretraining) or "planner"
    # (the aim-point baseline)
    config.seed = 0  # parameter initialisation and dropout (per step: fold_in(seed, step))
    config.num_devices = 0  # data-parallel devices (batch split over them): 0 = all local ones
    config.init_from = ""  # a DT workdir whose best checkpoint initialises every variable
    config.init_encoder_from = ""  # an AE (or DT) workdir whose best checkpoint gives the encoder
    config.embedding_cache = "memory"  # frozen encoder's cached embeddings: "memory", "disk"
    # (<workdir>/embeddings/*.npy, reused by a resumed run) or a directory shared by runs
    # (<dir>/<encoder fingerprint>/*.npy: runs with the same frozen encoder compute them once)

    config.data = ml_collections.ConfigDict()
    config.data.store = ""  # episode store directory; several: comma-separated
    config.data.episode_filter = "all"  # "all", "drift" or "nodrift" episodes (meta["drift"])
    config.data.val_fraction = 0.2  # share of episodes held out for validation (80/20)
    config.data.split_seed = 0  # seed of the episode-level train/validation split
    config.data.top_fraction = 1.0  # keep only this best fraction of the TRAINING episodes by
    # return (top-% behaviour cloning; 1: all); validation keeps its episodes
    config.data.top_exempt = ""  # stores of data.store (comma-separated) whose training
    # episodes are all kept: data.top_fraction ranks only the other stores' (a learner's
    # DAgger-labelled rollouts beside the best of the coach's laps)
    config.data.upweight_fraction = 0.0  # with data.upweight > 1: the training windows of this
    config.data.upweight = 1  # best fraction of the (kept) training episodes by return appear
    # `upweight` times per epoch, the others once (a data mix that keeps every episode)
    config.data.upweight_stores = ""  # stores of data.store (comma-separated) whose training
    # episodes alone are ranked for data.upweight_fraction ("": all; a learner's rollouts, so
    # that their fastest laps are counted more, not the coach's)
    config.data.action_labels = "executed"  # DT/BC targets on closed-loop episodes that hold
    # the coach's labels: "executed" (what was done), "expert" (the coach's actions, DAgger) or
    # "expert_steer" (the coach's steer, the rest as executed), "expert_steer_drift" (its steer
    # and its drift decision, the rest as executed); coach episodes: their actions
    config.data.advantage_horizon = 0.0  # > 0 (metres): weight each training step's loss by
    # exp(A / advantage_beta), at most advantage_max_weight, where A is how many steps sooner
    # than the training data's median at the same track position it covered the next
    # `advantage_horizon` metres (segment-level self-imitation; 0: every step weighs 1)
    config.data.advantage_beta = 2.0  # steps: the temperature of those weights
    config.data.advantage_max_weight = 20.0  # the largest weight (before the mean is scaled to 1)
    config.data.drift_onset_weight = 0.0  # > 0: the drift loss as a drift macro's decision
    # (controllers.DriftHold): on an episode whose coach held its drifts (meta hold_steps,
    # cooldown_steps), the steps its hold and cooldown dictated weigh 0, each drift onset this
    # much, the other steps 1 (input_pipeline.drift_decision_weights; 0: every step weighs 1)
    config.data.shuffle_seed = 0  # seed of the training order (reshuffled every epoch)
    config.data.window = "sliding"  # "episode": whole episodes padded to model.context_length;
    # "sliding": every K = model.context_length step window (the original DT's)
    config.data.pad_side = "right"  # where padding goes: "right" (after) or "left" (before)
    config.data.long_episodes = "error"  # whole-episode mode, episode > context: error|truncate|skip
    config.data.pad_multiple = 0  # whole-episode mode: 0 pads to model.context_length; N > 0 pads
    # to the longest episode rounded up to a multiple of N (less compute spent on padding)
    config.data.batch_size = 8  # examples (sequences, or frames for the AE) per step, all devices
    config.data.horizontal_flip = True  # autoencoder only: mirror frames with probability 1/2
    config.data.num_workers = 0  # grain worker processes reading batches (0: in this process)
    config.data.prefetch_buffer_size = 2  # batches read ahead (per worker)

    config.model = tiny_model(models.default_model_config())  # see models.default_model_config
    config.model.max_timestep = 2000  # timestep embedding size: must exceed the longest episode
    config.model.rtg_scale = 100.0  # returns-to-go are divided by this (a lap returns ~300)

    config.loss = ml_collections.ConfigDict()
    config.loss.weights = ml_collections.ConfigDict(  # weight of each predicted action's loss
        dict(steer=1.0, acceleration=1.0, drift=1.0, brake=1.0, aim=1.0))  # aim: model.aim_head
    config.loss.planner_steer_speed = 0.0  # planner only: > 0 also fits the coach's steer
    # tanh(planner_steer_speed * aim_x) (the planner's loss_steer); 0: the aim-point MSE alone

    config.optim = ml_collections.ConfigDict()
    config.optim.learning_rate = 1e-3  # peak learning rate of AdamW
    config.optim.warmup_steps = 10  # linear warmup from 0 to the peak
    config.optim.schedule = "constant"  # after warmup: "constant" or "cosine" decay to the end
    config.optim.end_learning_rate_fraction = 0.0  # cosine: final lr as a fraction of the peak
    config.optim.weight_decay = 1e-2  # AdamW decoupled decay of kernels only (no bias/norm/embed)
    config.optim.grad_clip_norm = 1.0  # clip gradients to this global norm (0: no clipping)
    config.optim.b1 = 0.9  # Adam first-moment decay
    config.optim.b2 = 0.999  # Adam second-moment decay
    config.optim.eps = 1e-8  # Adam denominator epsilon

    config.train = ml_collections.ConfigDict()
    config.train.steps = 100  # optimizer steps in all (a resumed run continues to this)
    config.train.log_every = 10  # steps between train/* and perf/* metric records
    config.train.eval_every = 50  # steps between validations (and best-checkpoint updates)
    config.train.checkpoint_every = 50  # steps between full checkpoints (and at the end)
    config.train.keep_checkpoints = 3  # full checkpoints kept (the best is kept apart)
    config.train.max_eval_batches = 0  # validation batches per evaluation (0: the whole split)
    config.train.progress_bar = True  # tqdm bar with loss and throughput on stderr
    config.train.plot_every = 0  # also redraw learning_curves.png every N steps (0: at evals)
    # train only these outputs' columns of the DT's action head (e.g. ("acceleration",)): every
    # other parameter and the BatchNorm statistics stay as init_from loaded them; (): all train
    config.train.only_outputs = ()
    return config
