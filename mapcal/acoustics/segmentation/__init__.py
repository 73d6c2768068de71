"""Active-element segmentation (moved into a package; split in the next commit)."""

from .fits import *  # noqa: F401,F403
from .fits import _Channels, _Line  # noqa: F401
