"""Exceptions the CLI and the pytest plugin turn into one readable line."""


class AuditError(Exception):
    """Base class for user-facing errors (bad input, bad configuration)."""


class AuditSetError(AuditError):
    """An audit set on disk is missing, incomplete, corrupted or inconsistent."""


class SimulatorUnavailable(AuditError):
    """ManiSkill/SAPIEN cannot be imported or cannot create an environment here."""
