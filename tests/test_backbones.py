"""Backbones: key layouts, block strides, and the offline ImageNet weights on real photographs."""

from __future__ import annotations

import csv
import math
import re

import numpy as np
import pytest
import torch

from conftest import data_dir
from nightloc.runtime.core.conditions import BinTable
from nightloc.runtime.core.errors import FormatError
from nightloc.runtime.core.records import ImageRecord
from nightloc.runtime.imaging.images import read_image
from nightloc.runtime.imaging.preprocess import resize_max_side, to_input
from nightloc.train.backbones import create_backbone, efficientnet, normalization, resnet
from nightloc.train.extract import extract_descriptors
from nightloc.train.model import build_model

torch.set_num_threads(2)

TORCHVISION_KEY = re.compile(
    r"^(conv1|bn1|fc|layer[1-4]\.\d+\.(conv[123]|bn[123]|downsample\.[01]))"
    r"\.(weight|bias|running_mean|running_var|num_batches_tracked)$"
)
#: ImageNet classes one expects in an Oxford street scene
STREET_CLASSES = {
    407: "ambulance",
    436: "beach wagon",
    468: "cab",
    475: "car mirror",
    511: "convertible",
    569: "garbage truck",
    609: "jeep",
    627: "limousine",
    654: "minibus",
    656: "minivan",
    665: "moped",
    670: "motor scooter",
    675: "moving van",
    704: "parking meter",
    705: "passenger car",
    717: "pickup",
    734: "police van",
    751: "racer",
    757: "recreational vehicle",
    779: "school bus",
    817: "sports car",
    829: "streetcar",
    864: "tow truck",
    867: "trailer truck",
    874: "trolleybus",
    919: "street sign",
    920: "traffic light",
    880: "unicycle",
    671: "mountain bike",
    444: "tandem",
    803: "snowplow",
    581: "grille",
    661: "Model T",
    573: "go-kart",
    879: "umbrella",
}


def test_resnet50_keys_follow_torchvision() -> None:
    sd = resnet.ResNet50().state_dict()
    assert len(sd) == 320  # torchvision resnet50().state_dict() has 320 entries
    assert all(TORCHVISION_KEY.match(k) for k in sd), [k for k in sd if not TORCHVISION_KEY.match(k)]
    for k, shape in {
        "conv1.weight": (64, 3, 7, 7),
        "layer1.0.downsample.0.weight": (256, 64, 1, 1),
        "layer3.5.bn3.running_var": (1024,),
        "layer4.0.conv2.weight": (512, 512, 3, 3),
        "fc.weight": (1000, 2048),
    }.items():
        assert tuple(sd[k].shape) == shape


def test_resnet50_loads_a_torchvision_file_by_name(tmp_path) -> None:
    src = resnet.ResNet50().eval()
    path = tmp_path / "resnet50-local.pth"
    torch.save(src.state_dict(), path)
    dst = create_backbone("resnet50", str(path)).eval()
    x = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        assert torch.equal(src(x), dst(x))
    bad = tmp_path / "other.pth"
    torch.save({"conv1.weight": torch.zeros(1)}, bad)
    with pytest.raises(FormatError, match="not a torchvision resnet50"):
        create_backbone("resnet50", str(bad))


def test_efficientnet_keys_match_the_package_exactly() -> None:
    ref = torch.load(efficientnet.imagenet_weights_path(), map_location="cpu", weights_only=True)
    own = efficientnet.EfficientNetLite0().state_dict()
    assert len(ref) == 296
    assert list(own) == list(ref)
    assert all(own[k].shape == ref[k].shape for k in ref)


@pytest.mark.parametrize("arch", ["resnet50", "efficientnet_lite0"])
@pytest.mark.parametrize("hw", [(96, 128), (97, 131)])
def test_blocks_end_at_strides_4_8_16_32(arch: str, hw: tuple[int, int]) -> None:
    net = create_backbone(arch, pretrained=False).eval()
    x = torch.rand(1, 3, *hw)
    with torch.no_grad():
        for stride, block in zip((4, 8, 16, 32), net.blocks(), strict=True):
            x = block(x)
            assert x.shape[-2:] == (math.ceil(hw[0] / stride), math.ceil(hw[1] / stride))
    assert x.shape[1] == net.out_dim


@pytest.fixture(scope="module")
def street_photos() -> list[np.ndarray]:
    """The 8 RobotCar demo photos (Oxford streets, day and night) at 256 px."""
    root = data_dir("robotcar-night-demo")
    files = sorted(root.glob("db/*.jpg")) + sorted(root.glob("query/*.jpg"))
    assert len(files) == 8
    return [resize_max_side(read_image(f), 256) for f in files]


@pytest.fixture(scope="module")
def imagenet_net() -> torch.nn.Module:
    return create_backbone("efficientnet_lite0", True).eval()


def _probs(net: torch.nn.Module, norm: torch.nn.Module, imgs: list[np.ndarray]) -> torch.Tensor:
    with torch.no_grad():
        return torch.cat([net(norm(torch.from_numpy(to_input(im)))).softmax(1) for im in imgs])


def test_efficientnet_imagenet_weights_recognise_street_scenes(street_photos, imagenet_net) -> None:
    """RobotCar photos (Oxford streets, day and night) -> cars, streetcars, traffic lights..."""
    imgs = street_photos
    norm = normalization("efficientnet_lite0")
    trained = _probs(imagenet_net, norm, imgs)
    torch.manual_seed(0)
    random = _probs(create_backbone("efficientnet_lite0", False).eval(), norm, imgs)
    street = sorted(STREET_CLASSES)
    for p in trained:  # every photo: a street-scene class among the top 5
        assert set(p.topk(5).indices.tolist()) & set(street)
    # street classes (3.5 % of ImageNet) take a large share of the mass; random weights do not
    assert trained[:, street].sum(1).mean() > 0.25
    assert random[:, street].sum(1).mean() < 0.1
    # trained predictions are far more peaked than those of random weights
    assert trained.max(1).values.mean() > 20 * random.max(1).values.mean()


def test_tf_same_padding_beats_symmetric_padding(street_photos) -> None:
    """The weights were trained with TF "same" padding: replacing it must cost street-class mass."""
    imgs = street_photos
    norm = normalization("efficientnet_lite0")
    net = create_backbone("efficientnet_lite0", True).eval()
    street = sorted(STREET_CLASSES)
    same = _probs(net, norm, imgs)[:, street].sum(1).mean()
    for m in net.modules():  # symmetric k//2 padding (what a plain nn.Conv2d port would do)
        if isinstance(m, efficientnet.SameConv2d) and m.kernel_size[0] > 1:
            m.forward = lambda x, m=m: torch.nn.functional.conv2d(
                x, m.weight, None, m.stride, m.kernel_size[0] // 2, 1, m.groups
            )
    sym = _probs(net, norm, imgs)[:, street].sum(1).mean()
    assert same > sym


def test_offtheshelf_model_finds_demo_night_queries_within_top_2() -> None:
    """docs/nordland-sped.md, RobotCar Seasons night demo: the off-the-shelf ImageNet EfficientNet-Lite0 at
    1024 px, scales 1, 0.7071, 0.5 ranks each night query's day image (pairs.csv) among the 5
    day images at rank 1 (query3 -> db3) or 2 (query1 -> db4, query2 -> db1)."""
    root = data_dir("robotcar-night-demo")
    with open(root / "pairs.csv", newline="", encoding="utf-8") as f:
        pairs = {row["query"]: row["db"] for row in csv.DictReader(f)}
    db_names = sorted(f"db/{p.name}" for p in (root / "db").glob("*.jpg"))
    assert len(db_names) == 5 and len(pairs) == 3 and set(pairs.values()) < set(db_names)
    model = build_model("efficientnet_lite0", 0, BinTable.paper(), True)
    recipe = {"max_side": 1024, "scales": [1.0, 0.7071, 0.5], "show_progress": False}
    db = extract_descriptors(
        model, [ImageRecord(n, root / n, "overcast-reference") for n in db_names], **recipe
    )
    q_names = sorted(pairs)
    q = extract_descriptors(model, [ImageRecord(n, root / n, "night") for n in q_names], **recipe)
    assert db.index.tolist() == list(range(5)) and q.index.tolist() == [0, 1, 2]  # every photo read
    scores = q.descriptors @ db.descriptors.T
    rank = {}
    for i, name in enumerate(q_names):
        order = [db_names[j] for j in np.argsort(-scores[i], kind="stable")]
        rank[name] = order.index(pairs[name]) + 1
    assert rank == {"query/query1.jpg": 2, "query/query2.jpg": 2, "query/query3.jpg": 1}
