"""uss-robot's prompts from command-line values and mask files, checked against the first frames as the server
checks them."""

import numpy as np
import pytest
from PIL import Image
from uss_client import protocol as P
from uss_client.prompting import build_prompt, check_prompt, read_mask


def test_prompts_from_command_line_values(tmp_path):
    assert build_prompt(text="the man in red") == P.text_prompt("the man in red")
    assert build_prompt(point="10,20.5", view=1) == P.point_prompt(10, 20.5, view=1)
    assert build_prompt(box="1,2,30,40") == P.box_prompt(1, 2, 30, 40)
    mask = np.zeros((12, 16), np.uint8)
    mask[2:5, 3:9] = 200
    Image.fromarray(mask).convert("RGB").save(tmp_path / "m.png")  # a colour PNG: luminance decides
    got = build_prompt(mask=tmp_path / "m.png")
    assert got["type"] == "mask" and got["mask"].dtype == np.uint8
    np.testing.assert_array_equal(got["mask"], (mask != 0).astype(np.uint8))


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({}, "give exactly one prompt"),
        ({"text": "a", "box": "1,2,3,4"}, r"give exactly one prompt .*\['text', 'box'\]"),
        ({"point": "1"}, "--point X,Y must be 2 comma-separated finite numbers, got '1'"),
        ({"box": "1,2,x,4"}, "--box X1,Y1,X2,Y2 must be 4 comma-separated numbers"),
        ({"box": "5,2,3,4"}, "x1 < x2 and y1 < y2"),
        ({"point": "1,nan"}, "finite numbers"),
        ({"mask": "/nonexistent/m.png"}, "--mask: no file at"),
    ],
)
def test_bad_prompt_values_are_refused_by_name(kwargs, message):
    with pytest.raises(ValueError, match=message):
        build_prompt(**kwargs)


def test_prompts_are_checked_against_the_first_frames_like_the_server_does():
    sizes = [(120, 160), (120, 160)]
    check_prompt(P.box_prompt(0, 0, 160, 120, view=1), sizes)
    with pytest.raises(ValueError, match=r"--box .* must satisfy 0 <= x1 < x2 <= 160"):
        check_prompt(P.box_prompt(10, 10, 161, 50), sizes)
    with pytest.raises(ValueError, match=r"--point 160,5 must satisfy 0 <= x < 160"):
        check_prompt(P.point_prompt(160, 5), sizes)
    with pytest.raises(ValueError, match="--view 2 is out of range: the source gives 2 view"):
        check_prompt(P.point_prompt(1, 1, view=2), sizes)
    with pytest.raises(ValueError, match="--mask is 10x10 but view 0's frame is 160x120"):
        check_prompt(P.mask_prompt(np.ones((10, 10), np.uint8)), sizes)
    with pytest.raises(ValueError, match="no nonzero"):
        check_prompt(P.mask_prompt(np.zeros((120, 160), np.uint8)), sizes)


def test_undecodable_mask_file_is_refused_by_name(tmp_path):
    path = tmp_path / "bad.png"
    path.write_bytes(b"not a png")
    with pytest.raises(ValueError, match="--mask: cannot read 'bad.png' as an image"):
        read_mask(path)
