"""Command-line specs, parsed without heavy imports: ``KEY=VALUE`` lists, tracker specs
(``"pgo:start_hypotheses=1"``) and the scripted controller's policy spec
(``"scripted:escape=1.5"``), shared by ``amber evaluate``, ``amber train --set`` and
:class:`agents.config.TrainConfig`."""

from __future__ import annotations

from typing import Any

__all__ = ["key_values", "parse_tracker", "scripted_escape"]


def key_values(items: list[str], what: str) -> dict[str, Any]:
    """``["key=value", ...]`` -> dict, values parsed as YAML scalars; ``what`` names the
    source in the error."""
    import yaml
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"{what}: {item!r} is not key=value")
        out[key.strip()] = yaml.safe_load(value)
    return out


def parse_tracker(spec: str) -> tuple[str, dict[str, Any]]:
    """``"name:key=value:..."`` -> (name, kwargs); values parsed as YAML scalars."""
    name, *opts = spec.split(":")
    return name, key_values(opts, f"tracker spec {spec!r}: option")


def scripted_escape(spec: str) -> float | None:
    """The escape of a policy spec ``"scripted"`` (0.0) or ``"scripted:escape=RAD"``; None
    for any other spec (a checkpoint path). A scripted spec with another option or a bad
    value raises ValueError."""
    from amber_env.scripted import check_escape
    name, *opts = str(spec).split(":")
    if name != "scripted":
        return None
    kw = key_values(opts, f"policy spec {str(spec)!r}: option")
    unknown = [o for o in opts if o.partition("=")[0].strip() != "escape"]
    if unknown:
        raise ValueError(f"policy spec {str(spec)!r}: unknown option "
                         f"{', '.join(map(repr, unknown))}; the scripted controller takes only "
                         "escape=RAD (e.g. scripted:escape=1.5)")
    return check_escape(kw.get("escape", 0.0))
