import pytest

import spark3r_kernels as sk


@pytest.mark.parametrize(
    ("frames", "expected"),
    [
        (1, (1, 1)),
        (100, (1, 1)),
        (101, (2, 3)),
        (300, (2, 8)),
        (301, (3, 8)),
        (500, (3, 13)),
        (501, (4, 13)),
        (1000, (4, 25)),
        (2000, (4, 50)),
    ],
)
def test_reduction_factors_boundaries(frames, expected):
    assert sk.reduction_factors(frames) == expected


@pytest.mark.parametrize("bad", [0, -3])
def test_reduction_factors_rejects_nonpositive(bad):
    with pytest.raises(ValueError, match="num_frames must be >= 1"):
        sk.reduction_factors(bad)


def test_reduction_factors_rejects_non_int():
    with pytest.raises(TypeError, match="num_frames must be an int"):
        sk.reduction_factors(10.0)


HIGH = {
    "vggt": set(range(11, 17)),
    "pi3": set(range(11, 17)),
    "da3": set(range(3, 13)),
    "vggt_omega": {10, 11, 12, 13, 15, 16, 17, 21},
}
SKIP = {"vggt_omega": {2, 6, 9, 14, 20}}
LAYERS = {"vggt": 24, "pi3": 18, "da3": 14, "vggt_omega": 24}


@pytest.mark.parametrize("name", sorted(LAYERS))
def test_every_preset_layer(name):
    preset = sk.get_preset(name)
    assert preset.num_layers == LAYERS[name]
    for layer in range(LAYERS[name]):
        got = sk.layer_r_kv(name, layer, 5)
        if layer in SKIP.get(name, set()):
            assert got is None
        elif layer in HIGH[name]:
            assert got == 5
        else:
            assert got == 15
        # the multiplier applies even at r_kv == 1 (short inputs get 3 on low layers)
        if got is not None and layer not in HIGH[name]:
            assert sk.layer_r_kv(name, layer, 1) == 3
            assert sk.layer_r_kv(name, layer, 4, multiplier=2) == 8


def test_preset_name_aliases():
    assert sk.get_preset("VGGT-Omega") is sk.get_preset("vggt_omega")


def test_custom_preset():
    p = sk.Preset(4, high=[1], skip=[3], multiplier=5)
    assert [sk.layer_r_kv(p, i, 2) for i in range(4)] == [10, 2, 10, None]
    assert p.r_kv(0, 2) == 10


def test_unknown_preset_message():
    with pytest.raises(ValueError, match=r"unknown preset='dust3r'.*allowed"):
        sk.layer_r_kv("dust3r", 0, 4)


def test_layer_out_of_range_message():
    with pytest.raises(ValueError, match=r"layer=24 is out of range for preset 'vggt': allowed 0..23"):
        sk.layer_r_kv("vggt", 24, 4)
    with pytest.raises(ValueError, match="layer=-1"):
        sk.layer_r_kv("pi3", -1, 4)


@pytest.mark.parametrize("bad", [0, 1.5, -2, "3"])
def test_layer_r_kv_rejects_bad_factor(bad):
    with pytest.raises(ValueError, match="r_kv must be an integer >= 1"):
        sk.layer_r_kv("vggt", 0, bad)


def test_preset_validation():
    with pytest.raises(ValueError, match="outside 0..3"):
        sk.Preset(4, high=[4])
    with pytest.raises(ValueError, match="both high-sensitivity and skipped"):
        sk.Preset(4, high=[1], skip=[1])
    with pytest.raises(ValueError, match="num_layers"):
        sk.Preset(0)
    with pytest.raises(ValueError, match="multiplier"):
        sk.Preset(3, multiplier=0)
