"""Data in and out: the plain types (views, test items), image decoding, the dataset
layouts (MAD-Sim, NeRF-synthetic), the model directory and atomic JSON writes."""

from .images import DatasetError, decode_image, read_image, resize_image, to_uint8, write_png
from .jsonio import utc_now, write_json_atomic
from .layouts import (
                      detect_layout,
                      load_mad_test,
                      load_mad_train,
                      load_nerf_split,
                      load_nerf_test,
                      load_test_items,
                      load_train_views,
)
from .model_dir import ProductModel, software_versions
from .views import GOOD, TestItem, View

__all__ = ["DatasetError", "decode_image", "read_image", "resize_image", "to_uint8",
           "write_png", "utc_now", "write_json_atomic", "detect_layout", "load_mad_test",
           "load_mad_train", "load_nerf_split", "load_nerf_test", "load_test_items",
           "load_train_views", "ProductModel", "software_versions", "GOOD", "TestItem", "View"]
