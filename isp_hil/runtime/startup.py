"""The garbage collector during a command's start-up.

Importing numpy, numba, Zenoh and the models, and loading the compiled kernels,
allocates hundreds of thousands of objects and frees few of them: every
collection meanwhile walks them all for nothing. A command holds collection
off from its start (``hold_collection``) to where its loop begins
(``startup_done``), which then moves what start-up made to the permanent
generation (``gc.freeze``), out of every later collection's way.
"""

from __future__ import annotations

import gc


def hold_collection() -> None:
    gc.disable()


def startup_done() -> None:
    gc.freeze()
    gc.enable()
