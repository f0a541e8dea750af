"""The ``dgh`` command line: one module per command group, each with ``register(subparsers)``.

    demo.py      dgh demo
    groom.py     dgh groom make|convert|info
    motion.py    dgh motion make|from-bvh
    avatar.py    dgh avatar info|voxelize
    animate.py   dgh animate
    bench.py     dgh bench
    simulate.py  dgh simulate
    dataset.py   dgh dataset geometry|appearance
    render.py    dgh render
    train.py     dgh train coarse|fine|appearance (torchrun: ``torchrun ... -m dgh_avatar.cli train coarse ...``)
    eval.py      dgh eval deformation|appearance
    view.py      dgh view
    _args.py     argument types and the options several commands share
    _inputs.py   what several commands read: motion files, avatars, Stage I datasets

A module imports only the standard library and ``_args`` at its top; everything heavy (torch,
numba, the adapters, the viewer) is imported inside its ``run_*`` handlers, so that ``dgh --help``
builds every parser in milliseconds. A new group is a module here plus its name in :data:`GROUPS`.
"""

#: the command groups in the order ``dgh --help`` lists them
GROUPS: tuple[str, ...] = ("demo", "groom", "motion", "avatar", "animate", "bench", "simulate", "dataset", "render",
                           "train", "eval", "view", "fit")
