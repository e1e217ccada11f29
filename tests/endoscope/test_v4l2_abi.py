"""The ctypes mirrors of linux/videodev2.h against the kernel's sizes, offsets and numbers."""

from __future__ import annotations

import ctypes

import pytest

from hw.endoscope import v4l2_abi as abi

# sizeof() on x86-64 / arm64 Linux, and the request numbers as printed by the kernel headers.
SIZES = {
    abi.v4l2_capability: 104,
    abi.v4l2_fmtdesc: 64,
    abi.v4l2_format: 208,
    abi.v4l2_requestbuffers: 20,
    abi.v4l2_buffer: 88,
    abi.v4l2_streamparm: 204,
    abi.v4l2_frmsizeenum: 44,
    abi.v4l2_frmivalenum: 52,
}
REQUESTS = {
    "VIDIOC_QUERYCAP": 0x80685600,
    "VIDIOC_ENUM_FMT": 0xC0405602,
    "VIDIOC_G_FMT": 0xC0D05604,
    "VIDIOC_S_FMT": 0xC0D05605,
    "VIDIOC_REQBUFS": 0xC0145608,
    "VIDIOC_QUERYBUF": 0xC0585609,
    "VIDIOC_QBUF": 0xC058560F,
    "VIDIOC_DQBUF": 0xC0585611,
    "VIDIOC_STREAMON": 0x40045612,
    "VIDIOC_STREAMOFF": 0x40045613,
    "VIDIOC_G_PARM": 0xC0CC5615,
    "VIDIOC_S_PARM": 0xC0CC5616,
    "VIDIOC_ENUM_FRAMESIZES": 0xC02C564A,
    "VIDIOC_ENUM_FRAMEINTERVALS": 0xC034564B,
}


@pytest.mark.parametrize("struct, size", SIZES.items(), ids=lambda v: getattr(v, "__name__", v))
def test_struct_sizes_match_the_kernel(struct, size):
    assert ctypes.sizeof(struct) == size


@pytest.mark.parametrize("name, value", REQUESTS.items())
def test_request_numbers_match_the_kernel(name, value):
    assert getattr(abi, name) == value
    assert abi.REQUEST_NAMES[value] == name


def test_buffer_offsets_of_the_fields_we_read():
    # timeval is 8-byte aligned after five u32: 4 bytes of padding at 20
    assert abi.v4l2_buffer.timestamp.offset == 24
    assert abi.v4l2_buffer.sequence.offset == 56
    assert abi.v4l2_buffer.m.offset == 64
    assert abi.v4l2_buffer.length.offset == 72
    assert abi.v4l2_format.fmt.offset == 8  # the union holds pointers: 8-byte aligned


def test_fourcc_round_trip():
    assert abi.fourcc("MJPG") == 0x47504A4D
    assert abi.fourcc("YUYV") == 0x56595559
    assert abi.fourcc_str(abi.PIX_FMT_MJPEG) == "MJPG"
    with pytest.raises(ValueError):
        abi.fourcc("MJPEG")
