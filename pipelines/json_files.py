"""Reading JSON settings files with errors that name the file and the problem."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any


def read_json_object(path: str | Path, what: str = "JSON file") -> dict[str, Any]:
    """The object a JSON file holds; ValueError if the file is missing, is not valid JSON, or
    holds something other than an object. `what` names the file in the message."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"{what} {path} does not exist") from None
    except IsADirectoryError:
        raise ValueError(f"{what} {path} is a folder, not a file") from None
    except json.JSONDecodeError as error:
        raise ValueError(f"{what} {path} is not valid JSON: {error}") from None
    except UnicodeDecodeError:
        raise ValueError(f"{what} {path} is not a text file") from None
    if not isinstance(data, dict):
        raise ValueError(f"{what} {path} must hold a JSON object of settings")
    return data
