"""README.md: its TOML examples are valid TOML and valid rig configuration."""

from __future__ import annotations

import json
import re
import tomllib
from pathlib import Path

from core.config import RigConfig

ROOT = Path(__file__).resolve().parents[2]


def test_every_toml_example_parses_and_validates():
    blocks = re.findall(r"```toml\n(.*?)```", (ROOT / "README.md").read_text(), re.S)
    assert len(blocks) >= 4
    for b in blocks:
        data = tomllib.loads(b)  # raises on an example that is not TOML
        if "type" in data:       # a [camera.source] table's body
            data = {"camera": {"source": data}}
        RigConfig.model_validate_json(json.dumps(data), strict=True)
