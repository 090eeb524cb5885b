"""Cache keys of the pipeline stages: a stage's output folder is named by its configuration."""
from __future__ import annotations

import hashlib
import json


def config_key(config, length: int = 12) -> str:
    """First `length` hex digits of sha1 over the canonical JSON of `config` (sorted keys;
    values JSON cannot encode are written with str()). Equal configurations give equal keys."""
    return hashlib.sha1(json.dumps(config, sort_keys=True, default=str).encode()).hexdigest()[:length]
