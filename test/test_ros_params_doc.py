"""Parameter declarations: docs/node.md's table and the descriptors follow config.py."""
from pathlib import Path

from grasp_perception.config import leaf_specs
from grasp_perception.ros.params import config_value, descriptor, markdown_table, ros_value
import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_docs_table_matches_the_declarations():
    text = (ROOT / 'docs' / 'node.md').read_text()
    begin, end = '<!-- parameters:begin -->\n', '<!-- parameters:end -->'
    table = text[text.index(begin) + len(begin):text.index(end)]
    assert table == markdown_table(), \
        'docs/node.md is stale: run python -m grasp_perception.ros.params docs/node.md'
    assert len(table.splitlines()) == len(leaf_specs()) + 2


@pytest.mark.parametrize('name, default, meta', leaf_specs(), ids=lambda x: str(x)[:40])
def test_every_leaf_has_a_described_ranged_descriptor(name, default, meta):
    desc = descriptor(name, default, meta)
    assert desc.name == name and desc.description == meta['description']
    if meta.get('choices'):
        assert all(f'`{c}`' in desc.additional_constraints for c in meta['choices'])
    if meta.get('min') is not None and not isinstance(default, bool):
        ranges = desc.integer_range if isinstance(default, int) else desc.floating_point_range
        assert (ranges[0].from_value, ranges[0].to_value) == (meta['min'], meta['max'])
    assert config_value(ros_value(default)) == default
