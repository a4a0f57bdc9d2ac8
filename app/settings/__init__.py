"""The service's settings: one class, every field also an ``MMITF_*`` environment variable. Its
fields are grouped by what they set: the models and their queue (:mod:`.inference`), the image
side (:mod:`.images`) and serving (:mod:`.serving`)."""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

from pydantic import Field, field_validator
from pydantic_settings import SettingsConfigDict

from app.settings.images import ImageSettings
from app.settings.inference import DEFAULT_WEIGHTS, InferenceSettings
from app.settings.serving import ServingSettings


# the groups' fields in this order: the models first, serving last (pydantic takes a class's
# bases' fields from the last base to the first)
class Settings(ServingSettings, ImageSettings, InferenceSettings):
    model_config = SettingsConfigDict(env_prefix="MMITF_", env_ignore_empty=True, extra="ignore")

    @field_validator(
        "api_keys", "cors_origins", "execution_providers", "trusted_proxies", mode="before"
    )
    @classmethod
    def _comma_separated(cls, value: object) -> object:
        if isinstance(value, str):
            text = value.strip()
            if text.startswith("["):
                return json.loads(text)
            return [v.strip() for v in text.split(",") if v.strip()]
        return value

    bench_routes: bool = Field(False, description="the load benchmark's extra routes")


def settings_table() -> str:
    """Every setting as ``docs/operations.md``'s table shows it (``python scripts/dump_settings.py``
    writes it there; a test fails when the two differ): its variable, default and description."""

    def shown(value: object) -> str:
        if value is None or value == []:
            return "–"
        if isinstance(value, Path):
            value = value.relative_to(DEFAULT_WEIGHTS.parent) if value.is_relative_to(
                DEFAULT_WEIGHTS.parent) else value  # fmt: skip
        if isinstance(value, bool):
            value = str(value).lower()
        if isinstance(value, list):
            value = ",".join(map(str, value))
        return f"`{value}`"

    rows = ["| variable | default | what |", "|---|---|---|"]
    for name, field in Settings.model_fields.items():
        default = field.get_default(call_default_factory=True)
        what = (field.description or "").replace("|", "\\|")
        rows.append(f"| `MMITF_{name.upper()}` | {shown(default)} | {what} |")
    return "\n".join(rows) + "\n"


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process's settings, read once from the environment (tests override the dependency)."""
    return Settings()
