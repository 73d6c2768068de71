"""Where mapcal's shipped files are: the MJCF models (``assets/ur5``) and the default configs (``configs``).

In a checkout (editable install or ``PYTHONPATH``) they are the repository's folders ``assets/ur5`` and
``configs``; an installed wheel carries copies under the package, ``mapcal/_data/assets/ur5`` and
``mapcal/_data/configs`` (``setup.py`` puts them there at build time), found with ``importlib.resources``.
Every lookup of an asset or a default config goes through this module.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

_CHECKOUT = Path(__file__).resolve().parent.parent  # the repository root when running from a checkout


def _data_dir(*parts: str) -> Path:
    """The folder ``parts`` (e.g. ``("assets", "ur5")``): the wheel's packaged copy, else the checkout's."""
    packaged = resources.files("mapcal").joinpath("_data", *parts)
    if packaged.is_dir():
        return Path(str(packaged))
    return _CHECKOUT.joinpath(*parts)


def asset_path(name: str) -> Path:
    """A file of the robot/probe/scene models, e.g. ``asset_path("ur5.xml")``."""
    return _data_dir("assets", "ur5") / name


def config_path(name: str) -> Path:
    """A default config, e.g. ``config_path("sim.toml")``."""
    return _data_dir("configs") / name
