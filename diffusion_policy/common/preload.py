"""Imports that must happen before a process creates its first EGL (offscreen MuJoCo) context.

triton, which diffusers and torch.compile pull in, segfaults when it is first imported after
MuJoCo has made an EGL context; importing it first makes every later policy load safe.
"""


def preload_torch_extensions() -> None:
    """Import triton now when it is installed (torch runs without it when it is not)."""
    try:
        import triton  # noqa: F401
    except Exception:  # noqa: BLE001 - absent or broken triton
        pass
