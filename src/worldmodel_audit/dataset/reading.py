"""Reading a set's JSON files: a document parsed with its path in every error, a task's episode entries with the
document's shape checked, and the entries checked against the trajectory schema."""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from worldmodel_audit.core.errors import AuditSetError
from worldmodel_audit.core.validation import check_document
from worldmodel_audit.dataset import schema


def read_json(path: Path) -> Any:
    """A JSON file's document; a missing, corrupted or crafted file is an AuditSetError naming it."""
    if not path.is_file():
        raise AuditSetError(f"{path}: file is missing")
    try:
        return json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise AuditSetError(f"{path}: not valid JSON ({exc}); the file is corrupted or truncated") from exc
    except RecursionError:
        raise AuditSetError(f"{path}: its JSON is nested too deeply to be ours (corrupted or crafted)") from None


def require(cond: bool, path: Path, what: str) -> None:
    """An AuditSetError naming `path` and `what` is wrong with it, unless `cond`."""
    if not cond:
        raise AuditSetError(f"{path}: {what}")


def read_episodes(root: Path, env_id: str, entry: Mapping[str, Any]) -> list[dict]:
    """A task's episode entries, with the document's shape checked (the entries themselves: `check_episodes`)."""
    json_path = root / entry["json"]
    doc = read_json(json_path)
    check_document({**doc, "episodes": []} if isinstance(doc, dict) else doc, schema.TRAJECTORY, str(json_path),
                   AuditSetError)
    require(isinstance(doc["episodes"], list), json_path, "malformed at $.episodes: not a list")
    require(doc["env_info"]["env_id"] == env_id, json_path, f"env_info.env_id is not {env_id}")
    episodes = doc["episodes"]
    require(len(episodes) == entry["episodes"], json_path,
            f"{len(episodes)} episodes, the manifest says {entry['episodes']} (truncated or mismatched)")
    return episodes


def check_episodes(root: Path, entry: Mapping[str, Any], episodes: list[dict]) -> None:
    """A task's episode entries checked against the trajectory schema."""
    check_document({"env_info": {"env_id": "", "env_kwargs": {}}, "episodes": episodes}, schema.TRAJECTORY,
                   str(root / entry["json"]), AuditSetError)
