import json

import numpy as np
import pytest
import torch
from PIL import Image

from ttf_vla.models.openvla import ImageProcessor


def test_matches_torchvision_resize_totensor_normalize(tiny_checkpoint_dir):
    transforms = pytest.importorskip("torchvision.transforms")
    processor = ImageProcessor.from_dir(tiny_checkpoint_dir)
    image = np.random.default_rng(0).integers(0, 256, (256, 256, 3), dtype=np.uint8)
    out = processor(image)
    pil = Image.fromarray(image)
    for tower, (mean, std) in enumerate(zip(processor.means, processor.stds)):
        reference = transforms.Compose(
            [
                transforms.Resize((224, 224), interpolation=transforms.InterpolationMode.BICUBIC, antialias=True),
                transforms.ToTensor(),
                transforms.Normalize(mean, std),
            ]
        )(pil)
        assert torch.equal(out.pixel_values[0, 3 * tower : 3 * tower + 3], reference)
    assert out.rgb.shape == (1, 3, 224, 224) and 0 <= out.rgb.min() and out.rgb.max() <= 1


def test_constants_come_from_the_file(tiny_checkpoint_dir, tmp_path):
    config = json.loads((tiny_checkpoint_dir / "preprocessor_config.json").read_text())
    config["means"][1] = [0.25, 0.25, 0.25]
    (tmp_path / "preprocessor_config.json").write_text(json.dumps(config))
    processor = ImageProcessor.from_dir(tmp_path)
    out = processor(np.full((224, 224, 3), 255, np.uint8))
    torch.testing.assert_close(out.pixel_values[0, 3:, 0, 0], torch.full((3,), 1.5))


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="preprocessor_config.json"):
        ImageProcessor.from_dir(tmp_path)
