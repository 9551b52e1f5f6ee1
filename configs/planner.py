"""The image-based aim-point planner (the paper's kind of baseline): the reference CNN encoder and
a Dense(2) + tanh head predict each frame's exact aim point (MSE), see jaxkart/planner.py.

    python train.py --config configs/planner.py --workdir runs/planner --config.data.store=data/episodes
    python train.py --config configs/planner.py:runlocal ...   # tiny, for a quick check
    python evaluate.py --controllers planner:runs/planner,coach_drift --out eval_planner/

Horizontal flips mirror the aim point with the frame (x changes sign). The encoder may start from
the pretrained autoencoder's: --config.init_encoder_from=runs/ae.
"""

from configs import default, paper


def get_config(arg=None):
    config = paper.paper_config(default.get_config(), arg)
    config.task = "planner"  # encoder + Dense(2) + tanh, aim-point MSE
    config.data.batch_size = 32  # frames per step (as the autoencoder)
    config.data.horizontal_flip = True  # frame and aim x mirrored together
    config.optim.learning_rate = 1e-3  # as the autoencoder
    config.loss.planner_steer_speed = 15.0  # also fit the coach's steer tanh(15 aim_x) (15 m/s:
    # the top speed at difficulty 0); 0: the aim-point MSE alone
    config.optim.warmup_steps = 500  # short warmup
    config.train.steps = 30_000  # ~13 epochs of 72k training frames (120 episodes x 600), batch 32
    config.train.eval_every = 3_000  # validation MSE over max_eval_batches
    config.train.checkpoint_every = 3_000  # full checkpoints
    config.train.max_eval_batches = 200  # 6400 validation frames per evaluation
    if arg == "runlocal":
        config.data.batch_size = 8
        config.optim.warmup_steps = 2
        config.train.steps = 20
        config.train.eval_every = 10
        config.train.checkpoint_every = 10
        config.train.max_eval_batches = 4
    return config
