"""Training: Stage I loops (:mod:`dgh_avatar.train.stage1`), Stage II (:mod:`dgh_avatar.train.appearance`)
and the training side of checkpoints (:mod:`dgh_avatar.train.checkpoint`; the file formats live in
:mod:`dgh_avatar.models.checkpoint`). The ``dgh train`` / ``dgh eval`` commands are
:mod:`dgh_avatar.commands.train` and :mod:`dgh_avatar.commands.eval`."""
