"""BagWriter.add_metadata: an extra metadata record, read back by the mcap reader."""

from __future__ import annotations

import pytest
from mcap.reader import make_reader

from cmm_ros.bag.writer import BagWriteError, BagWriter


def test_add_metadata_round_trip(tmp_path) -> None:
    path = tmp_path / 'md.mcap'
    with BagWriter(path) as w:
        w.add_metadata('cmm_ros.recording', {'complete': 'true', 'lost_total': '0'})
    with open(path, 'rb') as f:
        records = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    assert records['cmm_ros.recording'] == {'complete': 'true', 'lost_total': '0'}
    assert 'rosbag2' in records          # the writer's own record is still written at close


@pytest.mark.parametrize('name, record, match', [
    ('rosbag2', {'a': 'b'}, 'written by BagWriter itself'),
    ('cmm_ros.session', {'a': 'b'}, 'written by BagWriter itself'),
    ('', {'a': 'b'}, 'non-empty str'),
    ('x', {'a': 1}, 'keys and values must be str'),
])
def test_add_metadata_refuses_reserved_names_and_non_strings(tmp_path, name, record,
                                                             match) -> None:
    with BagWriter(tmp_path / 'bad.mcap') as w, pytest.raises(BagWriteError, match=match):
        w.add_metadata(name, record)


def test_add_metadata_after_close_is_refused(tmp_path) -> None:
    w = BagWriter(tmp_path / 'closed.mcap')
    w.close()
    with pytest.raises(BagWriteError, match='already closed'):
        w.add_metadata('x', {'a': 'b'})
