"""The dashboard's JavaScript keeps its own copy of the leaf flags (their texts, and which ones make a size
untrusted); these tests keep it in step with ``service.core.types``."""

import json
import re
from pathlib import Path

from service.core.types import LEAF_FLAGS, UNTRUSTED_SIZE_FLAGS

APP_JS = Path(__file__).resolve().parents[2] / "service" / "web" / "static" / "app.js"


def _js_object_keys(name: str) -> set[str]:
    body = re.search(r"const " + name + r" = \{(.*?)\};", APP_JS.read_text(encoding="utf-8"), re.S)
    assert body, f"{name} not found in app.js"
    return set(re.findall(r"(\w+)\s*:", body.group(1)))


def test_dashboard_untrusted_flags_are_the_services():
    m = re.search(r"const UNRELIABLE = new Set\((\[.*?\])\);", APP_JS.read_text(encoding="utf-8"), re.S)
    assert m, "UNRELIABLE not found in app.js"
    assert set(json.loads(m.group(1))) == set(UNTRUSTED_SIZE_FLAGS)


def test_dashboard_has_a_text_for_every_flag():
    assert set(LEAF_FLAGS) <= _js_object_keys("FLAG_TEXT")
