"""The UR DH kinematics moved to :mod:`mapcal.kinematics` (the real arm's drawing needs it too); the old name stays."""

from mapcal.kinematics import DH, TABLES, UR5, UR5E, dh_link_transforms, dh_table, fk_dh  # noqa: F401
