"""Training. Stage I: :mod:`~dgh_avatar.train.stage1` (the loop; every Stage I name stays importable
from it), :mod:`~dgh_avatar.train.stage1_data` (sequences and data sets),
:mod:`~dgh_avatar.train.stage1_batches` (volumes, scales, batches, rollout chains, feature pool),
:mod:`~dgh_avatar.train.stage1_losses`; Stage II: :mod:`~dgh_avatar.train.appearance`; shared:
:mod:`~dgh_avatar.train.loop` (learning rate, optimiser step, stop on a signal, log truncation, RNG
state), :mod:`~dgh_avatar.train.distributed` (torchrun / gloo), :mod:`~dgh_avatar.train.distill`
(the fast model's fit) and the training side of checkpoints (:mod:`~dgh_avatar.train.checkpoint`;
the file formats live in :mod:`dgh_avatar.models.checkpoint`). The ``dgh train`` / ``dgh eval``
commands are :mod:`dgh_avatar.commands.train` and :mod:`dgh_avatar.commands.eval`."""
