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


def test_bag_info_shows_loss_late_streams_and_target_outcomes(tmp_path, capsys) -> None:
    """What the records say is where a user looks: `cmm bag info` (text and --json), and
    `bag_info().records` for both readers (summary and stream)."""
    import yaml

    from cmm_ros.bag.reader import bag_info
    from cmm_ros.cli import main
    per_topic = {'/joint_states': {'lost': 7, 'gaps': 1, 'largest_gap': 7, 'received': 93,
                                   'publishers': 1, 'unnumbered': 0, 'before_first': 0},
                 '/probe/point': {'lost': 0, 'gaps': 0, 'largest_gap': 0, 'received': 50,
                                  'publishers': 2, 'unnumbered': 0, 'before_first': 83}}
    results = ('- {name: a, point: [0, 0, 0.4], status: accepted, samples: 3, '
               'window_ns: [1, 2]}\n- {name: b, point: [0, 0, 0.6], status: unreachable, '
               'samples: 0, window_ns: null}\n')
    path = tmp_path / 'rec.mcap'
    with BagWriter(path) as w:
        w.add_metadata('cmm_ros.recording', {'format': 'cmm_ros.recording/1',
                                             'complete': 'false', 'lost_total': '7',
                                             'yaml': yaml.safe_dump(per_topic)})
        w.add_metadata('cmm_ros.session_results',
                       {'format': 'cmm_ros.session_results/1', 'yaml': results})
    for recover in (False, True):
        assert bag_info(path, recover=recover).records['cmm_ros.recording']['lost_total'] == '7'
    assert main(['bag', 'info', str(path)]) == 0
    out = capsys.readouterr().out
    assert 'recording: PARTIAL, 7 messages lost, /joint_states 7' in out
    assert "begin after their publisher's first message" in out and '/probe/point 83' in out
    assert 'session targets: 2: 1 accepted, 1 unreachable' in out
