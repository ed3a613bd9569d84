"""The one pixel module: raw encodings, JPEG/PNG header checks before decoding, Pillow decoding
as training opens its images, and the resize rule; the vehicle sees what training saw."""
import array
import io
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image as PILImage
from sensor_msgs.msg import CompressedImage, Image

from offroad_vla_planner import messages, pixels
from offroad_vla_planner.pixels import InvalidImageError

sys.path.insert(0, str(Path(__file__).resolve().parent / 'helpers'))

import fuzz  # noqa: E402


def _photo(height=96, width=128, seed=0):
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    noise = np.random.default_rng(seed).normal(0, 8, (height, width, 1))
    rgb = np.stack([xx * 1.5 + 20, yy * 2 + 30, (xx + yy) + 10], axis=2) + noise
    return rgb.clip(0, 255).astype(np.uint8)


def test_encodings_are_the_union_of_the_node_and_the_bag_reader_case_insensitive():
    assert {'rgb8', 'bgr8', 'rgba8', 'bgra8', 'mono8', 'mono16'} <= set(pixels.RAW_ENCODINGS)
    assert {'8uc1', '8uc3', '16uc1', 'bayer_rggb8', 'bayer_bggr8', 'bayer_gbrg8',
            'bayer_grbg8', 'yuv422', 'uyvy', 'yuv422_yuy2', 'yuyv'} <= set(pixels.RAW_ENCODINGS)
    rgb = _photo(6, 8)
    msg = Image(height=6, width=8, encoding='8UC3', step=24, data=array.array('B', rgb.tobytes()))
    np.testing.assert_array_equal(pixels.image_to_rgb(msg), rgb)
    # Bayer: the mosaic of an RGB image demosaics back close to it (OpenCV, cv_bridge naming).
    mosaic = np.zeros((6, 8), np.uint8)
    mosaic[0::2, 0::2], mosaic[0::2, 1::2] = rgb[0::2, 0::2, 0], rgb[0::2, 1::2, 1]
    mosaic[1::2, 0::2], mosaic[1::2, 1::2] = rgb[1::2, 0::2, 1], rgb[1::2, 1::2, 2]
    bayer = Image(height=6, width=8, encoding='bayer_rggb8', step=8,
                  data=array.array('B', mosaic.tobytes()))
    out = pixels.image_to_rgb(bayer)
    assert out.shape == (6, 8, 3) and out.dtype == np.uint8
    with pytest.raises(InvalidImageError, match='even width') as info:
        pixels.image_to_rgb(Image(height=2, width=3, encoding='yuyv', step=6,
                                  data=array.array('B', bytes(12))))
    assert info.value.kind == 'size'


def test_the_result_is_writeable_even_from_read_only_data():
    """A bag's CDR buffer is read-only; the RGB array handed on must not be."""
    rgb = _photo(4, 6)
    for data in (np.frombuffer(rgb.tobytes(), np.uint8), rgb.tobytes()):
        layout = pixels.check_raw(4, 6, 'rgb8', 18, len(data))
        out = pixels.raw_to_rgb(layout, data)
        assert out.flags.writeable and out.flags.c_contiguous
        np.testing.assert_array_equal(out, rgb)


def test_mono16_is_rounded_not_truncated():
    values = np.array([[0, 128, 129, 32767, 32896, 65300, 65535]], '<u2')
    msg = Image(height=1, width=7, encoding='mono16', step=14,
                data=array.array('B', values.tobytes()))
    # (v * 255 + 32767) // 65535, where v >> 8 would give 0, 0, 0, 127, 128, 255, 255
    np.testing.assert_array_equal(pixels.image_to_rgb(msg)[0, :, 0],
                                  [0, 0, 1, 127, 128, 254, 255])


def test_bag_reader_tolerates_trailing_bytes_the_node_does_not():
    rgb = _photo(4, 5)
    msg = Image(height=4, width=5, encoding='rgb8', step=15,
                data=array.array('B', rgb.tobytes() + b'\x00' * 7))
    # (what the bag reader calls)
    np.testing.assert_array_equal(pixels.image_to_rgb(msg, exact_size=False), rgb)
    with pytest.raises(InvalidImageError) as info:
        messages.image_to_rgb(msg)
    assert info.value.kind == 'data_size'


def test_compressed_headers_are_judged_before_any_decode():
    # 600 bytes claiming 60000 x 60000, 69 bytes claiming 30000 x 30000 (issue 14), and a
    # header with plausible sides but more pixels than 70 bytes can hold.
    cases = {'size': [fuzz.jpeg_header(60000, 60000, 600), fuzz.png_header(30000, 30000),
                      fuzz.png_header(4000, 4000)],
             'header': [fuzz.png_header(0, 10)]}
    assert len(fuzz.png_header(30000, 30000)) < 70
    for kind, datas in cases.items():
        for data in datas:
            with pytest.raises(InvalidImageError) as info:
                pixels.check_compressed(data)
            assert info.value.kind == kind, info.value
    header = pixels.check_compressed(fuzz.jpeg_header(640, 480, 600))
    assert (header.format, header.width, header.height) == ('jpeg', 640, 480)
    png = cv2.imencode('.png', _photo())[1].tobytes()
    assert pixels.check_compressed(png) == pixels.CompressedHeader('png', 128, 96)
    for data, kind in ((png[:20], 'header'), (b'', 'empty'), (b'GIF89a' + bytes(9), 'container'),
                       (cv2.imencode('.jpg', _photo())[1].tobytes()[:300], 'truncated')):
        with pytest.raises(InvalidImageError) as info:
            pixels.check_compressed(data)
        assert info.value.kind == kind, (kind, info.value)


def test_every_fuzz_kind_is_classified_as_the_fuzzer_expects():
    """The specification of test/helpers/fuzz.py against the node's two stages."""
    for stream in ('raw', 'compressed'):
        for kind, expect, msg in fuzz.schedule(stream, 64, 1, 64, 48):
            if kind == 'zero_stamp':
                continue  # the node's callback judges stamps
            try:
                if stream == 'raw':
                    rgb = pixels.raw_to_rgb(messages.check_image(msg), msg.data)
                else:
                    data, header = messages.check_compressed_image(msg)
                    rgb = pixels.decode_compressed(data, msg.format, header)
                got = 'planned'
            except InvalidImageError as exc:
                got = exc.kind
            assert got == expect, (stream, kind)
            if got == 'planned':
                assert round(float(rgb[:8, :8].mean())) in fuzz.GOOD_MARKERS


def _extract_like_the_bag_reader(msg, msgtype, stem):
    """The image file the bag reader writes for a frame (``bag_images.write_image``)."""
    from offroad_vla_training.data.bag_images import image_file, write_image

    compressed = msgtype.endswith('CompressedImage')
    path = image_file(msg, compressed, str(stem))
    write_image(msg, compressed, path)
    return path


def test_the_node_sees_what_training_saw(tmp_path):
    """Training: the bag reader writes CompressedImage bytes as they are and raw frames as
    PNG of ``image_to_rgb``; the collator opens the file with Pillow and fits the pixel budget.
    The node: ``decode_compressed`` / ``raw_to_rgb``, then the planner's ``model_image``."""
    from offroad_vla_training.training.collate import load_image

    rgb = _photo(240, 320)
    budget = 2048
    jpeg = CompressedImage(format='jpeg', data=array.array(
        'B', cv2.imencode('.jpg', rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 85])[1].tobytes()))
    raw = messages.rgb_to_image(rgb, encoding='bgr8')
    for name, msg, msgtype in (('jpeg', jpeg, 'sensor_msgs/msg/CompressedImage'),
                               ('raw', raw, 'sensor_msgs/msg/Image')):
        path = _extract_like_the_bag_reader(msg, msgtype, tmp_path / name)
        trained = np.asarray(load_image(str(path), budget))
        if name == 'jpeg':
            seen = pixels.decode_compressed(bytes(msg.data))
        else:
            seen = messages.image_to_rgb(msg)
        on_vehicle = np.asarray(pixels.model_image(seen, budget))
        assert on_vehicle.shape[0] * on_vehicle.shape[1] <= budget
        np.testing.assert_array_equal(on_vehicle, trained, err_msg=name)
    # Full-size decoding is Pillow's, exactly as the collator opens the file.
    with PILImage.open(io.BytesIO(bytes(jpeg.data))) as image:
        np.testing.assert_array_equal(pixels.decode_compressed(bytes(jpeg.data)),
                                      np.asarray(image.convert('RGB')))


def test_fit_pixel_budget_is_one_function():
    from offroad_vla_training.training import collate

    assert collate.fit_pixel_budget is pixels.fit_pixel_budget
    image = PILImage.fromarray(_photo(300, 400))
    assert pixels.fit_pixel_budget(image, 10000).size == (115, 86)
    assert pixels.fit_pixel_budget(image, None) is image
    with pytest.raises(ValueError, match='max_pixels must be > 0'):
        pixels.fit_pixel_budget(image, 0)
