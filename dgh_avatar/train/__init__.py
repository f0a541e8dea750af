"""Training: Stage I loops (:mod:`dgh_avatar.train.stage1`), checkpoints
(:mod:`dgh_avatar.train.checkpoint`), and the ``dgh train`` / ``dgh eval`` commands
(:mod:`dgh_avatar.train.cli`)."""
