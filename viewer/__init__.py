"""The viewer (installed as ``dgh_avatar.viewer``): GL Gaussian splatting, headless or in a window.

    gl.py        GLSplatRenderer: instanced splat quads, headless through EGL or on a window's context
    controls.py  ViewerControls: camera / timeline / layers / modes state machine, no window needed
    sources.py   what is shown: a PLY, a sequence folder, or a live LayeredAvatar
    overlay.py   status line, help and timeline drawn over the scene (text rendered with PIL)
    app.py       ViewerApp (one frame into a framebuffer), the moderngl-window window and its loop

``dgh view`` is :mod:`dgh_avatar.commands.view`.

Nothing is imported here: moderngl and moderngl-window load only when these modules are used.
"""
