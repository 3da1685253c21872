"""Slow end-to-end runs (``pytest -m slow``): a whole generated class, trained with the cpu
preset at reduced size, then evaluated as ``splatpose eval`` does."""

import pytest

from core.anomaly import Detector
from core.evaluation import evaluate_detection, evaluate_pose
from core.io import load_test_items, load_train_views
from core.synth import SynthConfig, generate_class
from core.training import TrainConfig, build_model

pytestmark = pytest.mark.slow


def test_generated_class_end_to_end(tmp_path):
    cls = generate_class(tmp_path, 1, seed=0, config=SynthConfig.cpu(size=64, test_per_type=4))
    model = build_model(load_train_views(cls, 64), TrainConfig.cpu(size=64, iterations=1500))
    assert model.metadata["training"]["holdout_psnr"] > 27
    det = Detector(model)
    items = load_test_items(cls, det.working_size)
    pose = evaluate_pose(det, items)
    assert pose["success_rate"] > 0.7 and pose["rotation_error_median_rad"] < 0.02
    result = evaluate_detection(det, items)
    assert result["image_auroc"] > 0.7 and result["pixel_auroc"] > 0.9
