"""evaluation.recording on recordings cut or damaged at every kind of place: a cut file is read up
to its last complete chunk, a damaged chunk costs only its own messages, and files that are not
recordings of this project are refused or read without a crash."""

from __future__ import annotations

from pathlib import Path

import pytest
from mcap.reader import make_reader
from recording_helpers import GAMMA, RUN, T0, K, cut_file, follower_fields, leader_fields, small_chunks

from evaluation.analyze import analyze, format_report
from evaluation.recording import read_recording
from nodes import recorder as recmod
from shared.messages import encode


def test_truncation_at_every_kind_of_place(tmp_path):
    """A file of many small chunks, cut inside chunks, at chunk boundaries, inside the header,
    inside the magic: exactly the messages of the complete chunks before the cut are read."""
    path = tmp_path / "many.mcap"
    t0 = 1_700_000_000_000_000_000
    rec = recmod.Recorder(RUN, path, None, chunk_size=2048, flush_interval=None)
    rec.start()
    for i in range(300):
        rec.feed(K.leader_state, encode("leader_state", RUN, **leader_fields(i)), t0 + 2 * i * 1_000_000)
        if i % 3 == 0:
            rec.feed(K.follower_state("f1"), encode("follower_state", RUN, **follower_fields("f1", 0, i)),
                     t0 + (2 * i + 1) * 1_000_000)
        if i == 150:
            rec.feed(K.gamma, encode("gamma", RUN, node="evaluator", **GAMMA[0]), t0 + (2 * i + 1) * 1_000_000 + 1)
            rec.feed_liveliness(K.alive("follower", "f1"), "delete", t0 + (2 * i + 1) * 1_000_000 + 2)
    rec.feed(K.leader_state, b"not json", t0 + 10**12)
    s = rec.stop()
    assert s["messages"] == 300 + 100 + 1 and s["rejected_by"] == {"json": 1} and s["liveliness"] == 1
    full = read_recording(path)
    assert not full.truncated and full.error is None and full.message_count == 402
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    assert len(chunks) >= 8
    size = path.stat().st_size
    header_end = chunks[0].chunk_start_offset
    cuts = {3, 8, header_end - 1, header_end, header_end + 20, size // 2, size - 1, size - 30}
    for c in (chunks[1], chunks[len(chunks) // 2], chunks[-1]):
        cuts |= {c.chunk_start_offset + c.chunk_length // 2, c.chunk_start_offset + c.chunk_length,
                 c.chunk_start_offset + 5}
    all_msgs = {t: td.messages for t, td in full.topics.items()}
    for n in sorted(cuts):
        cut = cut_file(path, tmp_path / f"c{n}.mcap", n)
        rec_t = read_recording(cut)
        assert rec_t.truncated is True, n
        complete = [c for c in chunks if c.chunk_start_offset + c.chunk_length <= n]
        end = max((c.message_end_time for c in complete), default=-1)
        for topic, msgs in all_msgs.items():
            got = rec_t.topics[topic].messages if topic in rec_t.topics else []
            assert got == [m for m in msgs if m[0] <= end], (n, topic)
        res = analyze(cut)  # never raises on a cut file
        assert res["truncated"] is True and res["messages"] == rec_t.message_count
        assert "TRUNCATED" in format_report(res)
        # one way of saying where the file ends, whatever the reader tripped on
        assert rec_t.error.startswith(f"the file ends at byte {n}") or (n == 8 and "only the 8-byte MCAP magic"
                                                                        in rec_t.error), (n, rec_t.error)
        assert "error" not in rec_t.error and not rec_t.skipped, (n, rec_t.error)
    res = analyze(path)
    assert res["gaps"][K.leader_state]["missing_ticks"] == 0
    assert res["gaps"][K.follower_state("f1")]["missing_ticks"] == 99 * 2  # ticks 0, 3, ..., 297
    with pytest.raises(ValueError):
        read_recording(cut_file(Path(recmod.__file__), tmp_path / "not.mcap", 100))


def test_a_damaged_chunk_is_skipped_and_the_rest_of_the_file_is_read(tmp_path):
    """Bytes flipped inside a chunk (its decompression or CRC fails): that chunk's messages are missing, said so;
    every other chunk, and the footer, are read."""
    path = small_chunks(tmp_path)
    full = read_recording(path)
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    bad = chunks[len(chunks) // 2]
    data = bytearray(path.read_bytes())
    at = bad.chunk_start_offset + bad.chunk_length - 40  # inside the chunk's records, past its header
    data[at] ^= 0xFF
    data[at + 1] ^= 0xFF
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(data))
    got = read_recording(damaged)
    assert not got.truncated and got.error is None
    assert [(d["offset"], d["bytes"]) for d in got.skipped] == [(bad.chunk_start_offset, bad.chunk_length)]
    lost = [m for m in full.topics[K.leader_state].messages
            if bad.message_start_time <= m[0] <= bad.message_end_time]
    assert lost and got.topics[K.leader_state].messages == [m for m in full.topics[K.leader_state].messages
                                                            if m not in lost]
    res = analyze(damaged)
    assert res["damaged"] == got.skipped and res["messages"] == full.message_count - len(lost)
    report = format_report(res)
    last = bad.chunk_start_offset + bad.chunk_length - 1
    assert f"DAMAGED: bytes {bad.chunk_start_offset}..{last} are unreadable (" in report
    assert "TRUNCATED" not in report


def test_zeros_over_the_middle_of_a_complete_file_are_damage_and_the_chunks_after_them_are_read(tmp_path):
    """A file that keeps its end (footer, magic) but has bytes overwritten mid-way is not a cut: the
    chunks the damage touches are lost, said so, and reading goes on at the next chunk the summary
    names."""
    path = small_chunks(tmp_path)
    full = read_recording(path).topics[K.leader_state].messages
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    data = bytearray(path.read_bytes())
    a = chunks[3].chunk_start_offset + 100
    b = chunks[5].chunk_start_offset + 50
    data[a:b] = bytes(b - a)
    damaged = tmp_path / "zeros.mcap"
    damaged.write_bytes(bytes(data))
    got = read_recording(damaged)
    assert not got.truncated and got.skipped, got.error
    msgs = got.topics[K.leader_state].messages
    assert all(m in full for m in msgs)  # nothing made up from the damaged bytes
    touched = [c for c in chunks if c.chunk_start_offset < b and c.chunk_start_offset + c.chunk_length > a]
    kept = [m for m in full if not any(c.message_start_time <= m[0] <= c.message_end_time for c in touched)]
    assert msgs == kept and len(kept) < len(full)
    assert "DAMAGED" in format_report(analyze(got)) and "TRUNCATED" not in format_report(analyze(got))


def test_a_damaged_chunk_length_or_a_first_topic_in_a_lost_chunk_costs_that_chunk_only(tmp_path):
    """Damage that still frames as records (a chunk's length field, its opcode) loses only that
    chunk's messages, by the summary's chunk index; and the messages of a channel first defined in
    a damaged chunk are still read from the later chunks (the summary defines every channel)."""
    path = tmp_path / "two.mcap"
    rec = recmod.Recorder(RUN, path, None, chunk_size=2048, flush_interval=None)
    rec.start()
    for i in range(300):
        rec.feed(K.leader_state, encode("leader_state", RUN, **leader_fields(i)), T0 + 2 * i * 1_000_000)
        if i >= 20:  # a second topic, first seen in the second chunk or so
            rec.feed(K.follower_state("f1"), encode("follower_state", RUN, **follower_fields("f1", 0, i)),
                     T0 + (2 * i + 1) * 1_000_000)
    rec.stop()
    full = read_recording(path)
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    first_f1 = min(m[0] for m in full.topics[K.follower_state("f1")].messages)
    bad = next(c for c in chunks if c.message_start_time <= first_f1 <= c.message_end_time)
    for how in ("length", "opcode"):
        data = bytearray(path.read_bytes())
        if how == "length":
            data[bad.chunk_start_offset + 2] ^= 0x40  # a bit of the chunk's length field
        else:
            data[bad.chunk_start_offset] = 0x7F  # an opcode no reader knows
        damaged = tmp_path / f"{how}.mcap"
        damaged.write_bytes(bytes(data))
        got = read_recording(damaged)
        assert not got.truncated and got.orphans == 0, how
        assert [(d["offset"], d["bytes"]) for d in got.skipped] == [(bad.chunk_start_offset, bad.chunk_length)], how
        for topic, td in full.topics.items():
            want = [m for m in td.messages if not bad.message_start_time <= m[0] <= bad.message_end_time]
            assert got.topics[topic].messages == want, (how, topic)


def test_short_and_foreign_files(tmp_path):
    """A file shorter than the magic is a truncated recording only if it starts like one; JSON
    that is not an object, or fields of the wrong type, are undecodable or no tick stream, not a crash."""
    from mcap.writer import Writer

    (tmp_path / "hello.mcap").write_bytes(b"hello")
    with pytest.raises(ValueError, match="not an MCAP file"):
        read_recording(tmp_path / "hello.mcap")
    (tmp_path / "empty.mcap").write_bytes(b"")
    assert read_recording(tmp_path / "empty.mcap").truncated
    (tmp_path / "begun.mcap").write_bytes(b"\x89MC")
    assert read_recording(tmp_path / "begun.mcap").truncated
    with open(tmp_path / "foreign.mcap", "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("x", "jsonschema", b"{}")
        w.add_message(w.register_channel("/numbers", "json", sid), log_time=1, publish_time=1, data=b"[1, 2, 3]")
        w.add_message(w.register_channel("/pose", "json", sid), log_time=2, publish_time=2,
                      data=b'{"episode": [0], "tick": 1}')
        w.finish()
    rec = read_recording(tmp_path / "foreign.mcap")
    assert rec.topics["/numbers"].undecodable == 1 and rec.topics["/numbers"].messages == []
    res = analyze(rec)
    assert "missing_ticks" not in res["gaps"]["/pose"] and res["topics"]["/pose"]["count"] == 1


def test_a_damaged_summary_is_caught_by_its_crc_and_the_file_read_record_by_record(tmp_path):
    """One byte of a channel's topic flipped in the summary section: the mcap reader would hand
    over the wrong topic (it does not check the summary's CRC); the CRC catches it, and the
    records read one by one give the real topics and every message."""
    import struct

    path = small_chunks(tmp_path)
    full = read_recording(path)
    data = bytearray(path.read_bytes())
    footer = len(data) - 8 - 29
    _, _, start, _, crc = struct.unpack("<BQQQI", bytes(data[footer:footer + 29]))
    assert crc != 0  # the recorder writes the summary's CRC
    at = data.index(b"leader/state", start)  # the channel's topic in the summary section
    data[at] ^= 0x20  # 'l' -> 'L'
    bad = tmp_path / "bad_summary.mcap"
    bad.write_bytes(bytes(data))
    rec = read_recording(bad)
    assert set(rec.topics) == set(full.topics) and rec.message_count == full.message_count
    assert any("fails its check (CRC)" in d["error"] and d["summary"] for d in rec.skipped)
    (line,) = [ln for ln in format_report(analyze(rec)).splitlines() if ln.startswith("DAMAGED")]
    # the index is not used, nothing is skipped: the line says so, not that bytes were skipped
    assert "(the footer) and the summary section it points to fail their check (CRC)" in line
    assert "by itself loses nothing" in line and "skipped" not in line


def test_a_recording_joined_to_itself_is_read_once_and_said_to_be_so(tmp_path):
    """``cat a.mcap a.mcap``: the second copy's footer points into the first copy, so its check
    fails; the first copy is read record by record to its own end, the second is reported as
    bytes after the end, and no count is doubled."""
    path = small_chunks(tmp_path)
    clean = analyze(path)
    twice = tmp_path / "twice.mcap"
    twice.write_bytes(path.read_bytes() * 2)
    res = analyze(twice)
    assert res["messages"] == clean["messages"] and res["gamma"] == clean["gamma"]
    size = path.stat().st_size
    assert sorted((d["offset"], bool(d.get("summary")), bool(d.get("trailing"))) for d in res["damaged"]) == [
        (size, False, True), (2 * size - 37, True, False)]
    report = [ln for ln in format_report(res).splitlines() if ln.startswith("DAMAGED")]
    assert len(report) == 2 and not any("reading went on" in ln for ln in report), report
    assert "follow the recording's end" in report[0] and "(the footer)" in report[1]  # by offset
    # the second file of a restarted recorder joined to itself: its line counts the bytes left
    # out, not the index that was not used
    parts = []
    for n, (lo, hi) in enumerate(((0, 100), (100, 200))):
        part = tmp_path / (f"{RUN}.mcap" if n == 0 else f"{RUN}.{n}.mcap")
        rec = recmod.Recorder(RUN, part, None, chunk_size=2048, flush_interval=None)
        rec.start()
        for i in range(lo, hi):
            rec.feed(K.leader_state, encode("leader_state", RUN, **leader_fields(i)), T0 + i * 1_000_000)
        rec.stop()
        parts.append(part)
    parts[1].write_bytes(parts[1].read_bytes() * 2)
    res = analyze(parts)
    assert res["messages"] == 200 and [f["damaged"] for f in res["files"]] == [0, 1]
    assert f"file {parts[1]}: 100 messages, complete, 1 damaged part(s) left out" in format_report(res)


def test_bytes_after_a_complete_recordings_end_are_said_and_cost_nothing(tmp_path):
    """Junk appended after the footer and the closing magic (the file then no longer ends with the
    magic, so it is read record by record): every message is read, and the report says that bytes
    follow the end (it used to read exactly like the clean file, without a word)."""
    path = small_chunks(tmp_path)
    clean = analyze(path)
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(path.read_bytes() + bytes(range(256)) * 20)
    res = analyze(junk)
    assert res["messages"] == clean["messages"] and res["gamma"] == clean["gamma"] and not res["truncated"]
    size = path.stat().st_size
    assert [(d["offset"], d["bytes"], d.get("trailing")) for d in res["damaged"]] == [(size, 5120, True)]
    assert (f"DAMAGED: bytes {size}..{size + 5119} follow the recording's end (its footer and closing magic) and "
            "are not read") in format_report(res)
    assert not clean["damaged"]
