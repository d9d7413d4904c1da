"""The configuration: validation, flat names, the params file."""
from pathlib import Path

from grasp_perception.config import leaf_specs, params_yaml, PipelineConfig
import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_params_yaml_holds_the_defaults():
    text = (ROOT / 'config' / 'params.yaml').read_text()
    assert params_yaml() in text, 'config/params.yaml is stale: regenerate with params_yaml()'
    assert PipelineConfig.from_yaml(ROOT / 'config' / 'params.yaml') == PipelineConfig()


def test_every_leaf_is_documented():
    for name, default, meta in leaf_specs():
        assert meta['description'], name
        if meta.get('min') is not None:
            assert meta['min'] <= default <= meta['max'], name


def test_replace_and_round_trip(tmp_path):
    c = PipelineConfig().replace({'grasp.knn_k': 30, 'frames.camera_to_base_xyz': [0, 0, 1]})
    assert c.grasp.knn_k == 30 and c.frames.camera_to_base_xyz == (0.0, 0.0, 1.0)
    path = tmp_path / 'p.yaml'
    path.write_text(params_yaml(c))
    assert PipelineConfig.from_yaml(path) == c


@pytest.mark.parametrize('updates, match', [
    ({'grasp.knn_k': 1}, 'grasp.knn_k=1 is below'),
    ({'grasp.knn_k': 2.5}, 'integer'),
    ({'grasp.normal_method': 'ransac'}, 'not one of'),
    ({'grasp.voxel_size_m': float('nan')}, 'not finite'),
    ({'frames.camera_to_base_xyz': [0, 0]}, 'list of 3'),
    ({'frames.camera_to_base_quat': [0, 0, 0, 0]}, 'zero'),
    ({'frames.camera_to_base_quat': [2, 0, 0, 0]}, r'not a unit quaternion \(norm 2.0000\)'),
    ({'frames.target_frame': 'world'}, "target_frame='world' cannot be resolved"),
    ({'segmentation.sam.enabled': True, 'segmentation.sam.checkpoint': 'sam.pth'},
     "needs segmentation.segmenter: maskrcnn .* not 'depth'"),
    ({'segmentation.sam.enabled': True, 'segmentation.segmenter': 'maskrcnn'},
     'sam.checkpoint is empty'),
    ({'workspace.min_xyz': [0, 0, 1]}, 'below workspace.max_xyz'),
    ({'bin.enabled': 'yes'}, 'true or false'),
    ({'no.such.key': 1}, 'unknown parameter'),
])
def test_invalid_values_are_named(updates, match):
    with pytest.raises(ValueError, match=match):
        PipelineConfig().replace(updates)


def test_bad_params_files(tmp_path):
    bad = tmp_path / 'bad.yaml'
    bad.write_text('grasp_perception_node: {ros__parameters: {grasp: {knn_k: [1, 2]}}}')
    with pytest.raises(ValueError, match='knn_k'):
        PipelineConfig.from_yaml(bad)
    bad.write_text(':\n  - [')
    with pytest.raises(ValueError, match='not valid YAML'):
        PipelineConfig.from_yaml(bad)
    with pytest.raises(ValueError, match='cannot read'):
        PipelineConfig.from_yaml(tmp_path / 'missing.yaml')


def test_params_file_sections_match_as_rcl_does(tmp_path):
    path = tmp_path / 'ns.yaml'
    path.write_text('/**:\n  ros__parameters:\n    grasp: {knn_k: 40}\n'
                    '/camera/grasp_perception_node:\n  ros__parameters:\n'
                    '    grasp: {voxel_size_m: 0.004}\n'
                    'other_node:\n  ros__parameters:\n    grasp: {knn_k: 7}\n')
    c = PipelineConfig.from_yaml(path)
    assert (c.grasp.knn_k, c.grasp.voxel_size_m) == (40, 0.004)
    path.write_text('other_node:\n  ros__parameters:\n    grasp: {knn_k: 7}\n')
    with pytest.raises(ValueError, match='no section for node'):
        PipelineConfig.from_yaml(path)
