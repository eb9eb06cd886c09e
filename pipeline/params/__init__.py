"""Every tunable of the method in one place, the published values as defaults.

Each stage owns one frozen dataclass (one module per stage); :class:`Params` groups
them. Values can be overridden from a TOML file whose tables are named after the
stages (``[optimize]\\nlambda_a = 120``) and from the command line; the manifest of
every stage records the section it used.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Any

from pipeline.errors import InputError, UnknownNameError
from pipeline.params.contact import ContactParams
from pipeline.params.optimize import OptimizeParams
from pipeline.params.prepare import PrepareParams
from pipeline.params.rank import RankParams
from pipeline.params.report import ReportParams
from pipeline.params.sample import SampleParams
from pipeline.params.shake import ShakeParams

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = [
    "ContactParams",
    "OptimizeParams",
    "Params",
    "PrepareParams",
    "RankParams",
    "ReportParams",
    "SampleParams",
    "ShakeParams",
    "load_params",
    "section_dict",
]


@dataclasses.dataclass(frozen=True)
class Params:
    prepare: PrepareParams = PrepareParams()
    contact: ContactParams = ContactParams()
    sample: SampleParams = SampleParams()
    optimize: OptimizeParams = OptimizeParams()
    rank: RankParams = RankParams()
    shake: ShakeParams = ShakeParams()
    report: ReportParams = ReportParams()

    def with_overrides(self, overrides: dict[str, dict[str, Any]], source: str = "overrides") -> "Params":
        """Returns a copy with ``{section: {field: value}}`` applied, type-checked per field."""
        sections = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        for section_name, values in overrides.items():
            if section_name not in sections:
                raise UnknownNameError("parameter section", section_name, sections, where=source)
            if not isinstance(values, dict):
                raise InputError(f"{source}: [{section_name}] must be a table of values")
            current = sections[section_name]
            fields = {f.name: f for f in dataclasses.fields(current)}
            changes = {}
            for key, value in values.items():
                if key not in fields:
                    raise UnknownNameError(f"parameter of [{section_name}]", key, fields, where=source)
                changes[key] = _coerce(getattr(current, key), value, f"{source}: {section_name}.{key}")
            try:
                sections[section_name] = dataclasses.replace(current, **changes)
            except UnknownNameError as error:  # a field's value checked by its section
                raise UnknownNameError(error.kind, error.name, error.available,
                                       where=f"{source}: [{section_name}]") from None
        return Params(**sections)


def _coerce(default: Any, value: Any, where: str) -> Any:
    """Converts ``value`` to the type of ``default``; raises InputError naming ``where``."""
    try:
        if isinstance(default, bool):
            if isinstance(value, str):
                if value.lower() in ("1", "true", "yes", "on"):
                    return True
                if value.lower() in ("0", "false", "no", "off"):
                    return False
                raise ValueError(value)
            return bool(value)
        if isinstance(default, tuple):
            items = value.split(",") if isinstance(value, str) else list(value)
            kind = type(default[0]) if default else float
            return tuple(kind(v) for v in items)
        if isinstance(default, int):
            if isinstance(value, float) and not value.is_integer():
                raise ValueError(value)
            return int(value)
        if isinstance(default, float):
            return float(value)
        return type(default)(value)
    except (TypeError, ValueError):
        raise InputError(f"{where}: cannot use {value!r} (expected {type(default).__name__})") from None


def load_params(toml_path: Path | None = None, cli_overrides: list[str] | None = None) -> Params:
    """Builds Params from defaults, an optional TOML file, then ``section.field=value`` strings.

    Args:
        toml_path: a TOML file with one table per stage, or None.
        cli_overrides: strings like ``"optimize.lambda_a=120"``; applied after the file.
    """
    params = Params()
    if toml_path is not None:
        path = Path(toml_path)
        try:
            data = tomllib.loads(path.read_text())
        except FileNotFoundError:
            raise InputError(f"parameter file {path} does not exist") from None
        except tomllib.TOMLDecodeError as error:
            raise InputError(f"parameter file {path} is not valid TOML: {error}") from None
        params = params.with_overrides(data, source=str(path))
    overrides: dict[str, dict[str, Any]] = {}
    for item in cli_overrides or []:
        key, sep, value = item.partition("=")
        section, dot, field = key.partition(".")
        if not sep or not dot:
            raise InputError(f"--set {item!r}: write SECTION.FIELD=VALUE, e.g. optimize.lambda_a=120")
        overrides.setdefault(section.strip(), {})[field.strip()] = value.strip()
    return params.with_overrides(overrides, source="--set")


def section_dict(section: Any) -> dict[str, Any]:
    """A JSON-ready dict of one parameter section (tuples become lists)."""
    return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(section).items()}
