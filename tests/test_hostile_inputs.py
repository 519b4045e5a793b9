"""Property-based: malformed metadata rows and malformed safetensors files end in the project's one-line
errors (``MetadataError`` / ``FileNotFoundError`` for data, ``CheckpointError`` for checkpoints), never
in another exception.

Each example starts from a valid input and breaks it the way a hostile or careless file could: fields
dropped or replaced by values of any type (NaN, huge numbers, arrays of any shape, absolute and ``..``
paths, bytes), and for safetensors a header of any JSON, any dtype / shape / offsets, a lying length
prefix, and a config in the metadata with fields of any type and size.
"""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from b23d.checkpoint import CheckpointError, check_weights_fit, load_checkpoint
from b23d.config import get_config, to_dict
from b23d.data import PairDataset
from b23d.data.manifest import MetadataError
from b23d.data.safe_pickle import safe_dump_pickle
from tests.test_dataset import write_prepared

SETTINGS = settings(
    max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)

HOSTILE_PATHS = st.sampled_from(
    ["", "/etc/passwd", "../outside.png", "sc/../../x.npy", "~root/x", "a\x00b", "sc", "sc/missing.png",
     "sc/cloud_000.npy", "sc/color_000.png", "sc/depth_000.png", "sc/camera-intrinsics.txt", "."]
)  # fmt: skip
SCALARS = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=12),
    st.binary(max_size=8),
    HOSTILE_PATHS,
)
MATRICES = st.one_of(
    arrays(np.float64, st.sampled_from([(4, 4), (3, 4), (16,), (), (4, 4, 1), (0, 4)])),
    arrays(np.int64, (4, 4)),
    arrays(np.float32, (4, 4), elements=st.floats(-2, 2, width=32)),
    st.lists(st.lists(st.floats(), min_size=4, max_size=4), min_size=4, max_size=4),
    st.lists(st.lists(SCALARS, max_size=4), max_size=5),
)
VALUES = st.one_of(SCALARS, MATRICES, st.dictionaries(st.text(max_size=4), SCALARS, max_size=3))
KEYS = ("scene_name", "image_file", "depth_file", "cloud_file", "overlap", "cloud_to_image")


def _valid_entry() -> dict:
    return {
        "scene_name": "sc",
        "image_file": "sc/color_000.png",
        "depth_file": "sc/depth_000.png",
        "cloud_file": "sc/cloud_000.npy",
        "overlap": 0.75,
        "cloud_to_image": np.eye(4),
    }


@st.composite
def entries(draw) -> object:
    """A metadata list with at least one broken row (or not a list at all)."""
    if draw(st.integers(0, 9)) == 0:
        return draw(st.one_of(SCALARS, st.dictionaries(st.text(max_size=4), SCALARS), st.lists(SCALARS)))
    rows = []
    for _ in range(draw(st.integers(1, 3))):
        row = _valid_entry()
        for key in draw(st.lists(st.sampled_from(KEYS), min_size=1, max_size=3, unique=True)):
            if draw(st.booleans()):
                row[key] = draw(VALUES)
            else:
                del row[key]
        row.update(draw(st.dictionaries(st.text(max_size=6), SCALARS, max_size=2)))
        rows.append(row)
    return rows


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    path = tmp_path_factory.mktemp("hostile")
    write_prepared(path)
    return path


def _one_line(error: BaseException) -> None:
    assert "\n" not in str(error), repr(error)


@SETTINGS
@given(metadata=entries())
def test_malformed_metadata_rows_end_in_one_line_errors(root, metadata):
    safe_dump_pickle(metadata, root / "metadata" / "train.pkl")
    try:
        dataset = PairDataset(root, "train")
        for index in range(len(dataset)):
            dataset[index]
    except (MetadataError, FileNotFoundError) as error:
        _one_line(error)


@SETTINGS
@given(
    content=st.one_of(
        st.binary(max_size=80),
        st.lists(st.lists(SCALARS.map(str), max_size=4), max_size=4).map(
            lambda rows: "\n".join(" ".join(row) for row in rows)
        ),
        arrays(np.float64, (3, 3)).map(lambda m: "\n".join(" ".join(repr(v) for v in row) for row in m)),
    )
)
def test_malformed_intrinsics_end_in_one_line_errors(root, content):
    write_prepared(root)
    target = root / "data" / "sc" / "camera-intrinsics.txt"
    target.write_bytes(content if isinstance(content, bytes) else content.encode())
    try:
        PairDataset(root, "train")[0]
    except (MetadataError, FileNotFoundError) as error:
        _one_line(error)


# ---------------------------------------------------------------- safetensors

JSON_VALUES = st.recursive(
    st.one_of(
        st.none(),
        st.booleans(),
        st.integers(min_value=-(2**70), max_value=2**70),
        st.floats(allow_nan=True, allow_infinity=True),
        st.text(max_size=12),
        HOSTILE_PATHS,
    ),
    lambda children: (
        st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=6), children, max_size=4)
    ),
    max_leaves=12,
)


DTYPES = st.sampled_from(["F32", "F16", "BF16", "F64", "I64", "I8", "U8", "BOOL", "XX", "", 3, None])
SHAPES = st.one_of(
    st.lists(st.integers(0, 8), max_size=3),
    st.lists(st.integers(-(2**63), 2**64), max_size=3),
    JSON_VALUES,
)
OFFSETS = st.one_of(st.lists(st.integers(-(2**40), 2**40), min_size=2, max_size=2), JSON_VALUES)


@st.composite
def configs(draw) -> object:
    """A synth-small config dict with fields replaced by anything, or not a config at all."""
    if draw(st.integers(0, 5)) == 0:
        return draw(JSON_VALUES)
    config = to_dict(get_config("synth-small"))
    for _ in range(draw(st.integers(1, 3))):
        section = draw(st.sampled_from([None, *[k for k, v in config.items() if isinstance(v, dict) and v]]))
        target = config if section is None else config[section]
        key = draw(st.sampled_from(sorted(target)))
        target[key] = draw(
            st.one_of(JSON_VALUES, st.integers(0, 10**9), st.lists(st.integers(-5, 10**6), max_size=80))
        )
    return config


@st.composite
def safetensors_files(draw) -> bytes:
    """Half well-formed containers (consistent offsets and length) around hostile metadata, so the
    config checks are reached; half hostile containers (any dtype, shape, offsets, length prefix)."""
    well_formed = draw(st.booleans())
    tensors, data, offset = {}, b"", 0
    for i in range(draw(st.integers(0, 3))):
        name = draw(st.text(min_size=1, max_size=8).filter(lambda n: n != "__metadata__")) + str(i)
        if well_formed:
            count = draw(st.integers(0, 4))
            tensors[name] = {"dtype": "F32", "shape": [count], "data_offsets": [offset, offset + 4 * count]}
            offset += 4 * count
        else:
            tensors[name] = {"dtype": draw(DTYPES), "shape": draw(SHAPES), "data_offsets": draw(OFFSETS)}
    data = bytes(offset) if well_formed else draw(st.binary(max_size=64))
    metadata: object = {}
    if well_formed or draw(st.booleans()):
        step = draw(st.sampled_from(["3", "-1", "x", "1e9", "99999999999999999999"]))
        metadata = {"format": "1", "config": json.dumps(draw(configs())), "step": step}
    elif draw(st.booleans()):
        metadata = draw(JSON_VALUES)
    header = json.dumps({**tensors, "__metadata__": metadata}).encode()
    if not well_formed and draw(st.integers(0, 4)) == 0:
        header = draw(st.binary(max_size=40))
    length = len(header)
    if not well_formed:
        length = draw(st.sampled_from([length, length + 3, max(length - 3, 0), 2**63 - 1, 0]))
    return struct.pack("<Q", length) + header + data


@SETTINGS
@given(content=safetensors_files())
def test_malformed_safetensors_files_end_in_one_line_checkpoint_errors(tmp_path, content):
    path = tmp_path / "hostile.safetensors"
    path.write_bytes(content)
    try:
        checkpoint = load_checkpoint(path)
        check_weights_fit(checkpoint)  # a config that parses must still fit its (few) tensors
    except CheckpointError as error:
        _one_line(error)
