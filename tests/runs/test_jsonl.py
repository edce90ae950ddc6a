import json

import pytest

from ttf_vla.runs.jsonl import append_line, read_lines


def test_a_torn_last_line_is_cut_so_the_next_append_stands_alone(tmp_path):
    path = tmp_path / "log.jsonl"
    path.write_text(json.dumps({"step": 1}) + "\n" + '{"step": ')
    assert read_lines(path, repair=False) == [{"step": 1}]
    assert path.read_text().endswith('{"step": ')  # without repair the file is left as found
    assert read_lines(path) == [{"step": 1}]
    append_line(path, {"step": 2})
    assert read_lines(path) == [{"step": 1}, {"step": 2}]


def test_a_whole_last_record_without_its_newline_is_kept(tmp_path):
    path = tmp_path / "log.jsonl"
    path.write_text(json.dumps({"step": 1}) + "\n" + json.dumps({"step": 2}))
    assert read_lines(path) == [{"step": 1}, {"step": 2}]
    append_line(path, {"step": 3})
    assert read_lines(path) == [{"step": 1}, {"step": 2}, {"step": 3}]


def test_a_bad_line_before_the_last_is_an_error_that_names_it(tmp_path):
    path = tmp_path / "log.jsonl"
    path.write_text('{"step": 1}\nnot json\n{"step": 3}\n')
    with pytest.raises(ValueError, match=r"log\.jsonl:2 is not valid JSON"):
        read_lines(path)


def test_a_missing_file_reads_as_empty(tmp_path):
    assert read_lines(tmp_path / "absent.jsonl") == []
