"""
ROS parameter declarations derived from the config dataclasses, and their docs table.

``grasp_perception.config`` is the single source of parameter names: every leaf of
:class:`~grasp_perception.config.PipelineConfig` becomes one ROS parameter named by
its dotted path, with the field's description and range. :func:`markdown_table` is
the table in ``docs/node.md`` (a test checks that they agree).
"""
from __future__ import annotations

from typing import Any

from ..config import leaf_specs, PipelineConfig

_INT64_MIN, _INT64_MAX = -2 ** 63, 2 ** 63 - 1
_FLOAT_MAX = 1.7976931348623157e308


def ros_value(default: Any) -> Any:
    """Return the ROS parameter value of a config value (tuples become float lists)."""
    if isinstance(default, tuple):
        return [float(v) for v in default]
    return default


def config_value(value: Any) -> Any:
    """Return the config value of a ROS parameter value (arrays become tuples)."""
    if isinstance(value, (list, tuple)) or type(value).__name__ == 'array':
        return tuple(value)
    return value


def type_name(default: Any) -> str:
    """ROS parameter type of a config default: bool, integer, double, string, double[N]."""
    if isinstance(default, bool):
        return 'bool'
    if isinstance(default, int):
        return 'integer'
    if isinstance(default, float):
        return 'double'
    if isinstance(default, tuple):
        return f'double[{len(default)}]'
    return 'string'


def constraint_text(default: Any, meta: dict) -> str:
    """Human-readable allowed values of one parameter."""
    if meta.get('choices'):
        return 'one of ' + ', '.join(f'`{c}`' for c in meta['choices'])
    if meta.get('length') is not None:
        return f'{meta["length"]} finite numbers'
    lo, hi = meta.get('min'), meta.get('max')
    if lo is not None and hi is not None:
        return f'{lo} to {hi}'
    if lo is not None:
        return f'>= {lo}'
    if hi is not None:
        return f'<= {hi}'
    return ''


def descriptor(name: str, default: Any, meta: dict) -> Any:
    """Build the ``ParameterDescriptor`` of one config leaf (with its range when known)."""
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

    desc = ParameterDescriptor(name=name, description=meta.get('description', ''),
                               additional_constraints=constraint_text(default, meta))
    lo, hi = meta.get('min'), meta.get('max')
    if lo is None and hi is None or isinstance(default, bool):
        return desc
    if isinstance(default, int):
        desc.integer_range = [IntegerRange(
            from_value=int(lo) if lo is not None else _INT64_MIN,
            to_value=int(hi) if hi is not None else _INT64_MAX, step=1)]
    elif isinstance(default, float):
        desc.floating_point_range = [FloatingPointRange(
            from_value=float(lo) if lo is not None else -_FLOAT_MAX,
            to_value=float(hi) if hi is not None else _FLOAT_MAX, step=0.0)]
    return desc


def _format_default(default: Any) -> str:
    if isinstance(default, bool):
        return 'true' if default else 'false'
    if isinstance(default, str):
        return f"`'{default}'`"
    if isinstance(default, tuple):
        return '`[' + ', '.join(repr(float(v)) for v in default) + ']`'
    return f'`{default!r}`'


def markdown_table(cls: type = PipelineConfig) -> str:
    """Markdown table of every parameter: name, type, default, allowed values, description."""
    rows = ['| Parameter | Type | Default | Allowed | Description |',
            '|---|---|---|---|---|']
    for name, default, meta in leaf_specs(cls):
        description = meta.get('description', '').replace('|', '\\|')
        rows.append(f'| `{name}` | {type_name(default)} | {_format_default(default)} | '
                    f'{constraint_text(default, meta)} | {description} |')
    return '\n'.join(rows) + '\n'


BEGIN, END = '<!-- parameters:begin -->\n', '<!-- parameters:end -->'


def update_docs(path: str) -> bool:
    """Rewrite the parameter table between the markers of ``path``; True if it changed."""
    from pathlib import Path

    doc = Path(path)
    text = doc.read_text()
    if BEGIN not in text or END not in text:
        raise ValueError(f'{path} has no {BEGIN.strip()} ... {END} block')
    start, stop = text.index(BEGIN) + len(BEGIN), text.index(END)
    new = text[:start] + markdown_table() + text[stop:]
    if new != text:
        doc.write_text(new)
    return new != text


if __name__ == '__main__':
    import sys

    # python -m grasp_perception.ros.params docs/node.md
    changed = update_docs(sys.argv[1] if len(sys.argv) > 1 else 'docs/node.md')
    print('updated' if changed else 'up to date')
