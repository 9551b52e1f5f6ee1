"""The paper's FullModel: steer, acceleration and drift, the encoder initialised from the
pretrained autoencoder and trained on, all data.

    python train.py --config configs/full.py --workdir runs/full \
        --config.init_encoder_from=runs/ae --config.data.store=data/episodes
    # frozen encoder, embeddings computed once (fast on CPU):
    #   ... --config.model.frozen_encoder=True
"""

from configs import default, paper


def get_config(arg=None):
    config = paper.paper_config(default.get_config(), arg)
    config.init_encoder_from = ""  # set to the autoencoder workdir on the command line
    config.model.predict = ("steer", "acceleration", "drift")  # learned outputs (brake unused)
    return config
