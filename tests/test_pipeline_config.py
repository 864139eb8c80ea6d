"""Settings from files and KEY=VALUE strings: typing, validation, order, presets, the round trip through
``--dump-config``, and docs/CONFIG.md listing every key with its default."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import pytest
import yaml
from click.testing import CliRunner

from nfvo.cli import cli
from nfvo.errors import NfvoError
from nfvo.pipeline.config import TrackConfig, apply_settings, load_config, presets

DOC = Path(__file__).resolve().parents[1] / "docs" / "CONFIG.md"


def test_values_are_typed_by_their_field():
    c = load_config(sets=["keep=0.3", "window=8", "prefetch=false", "max_rotation_change=none", "flow=dis-fast",
                          "refine=none", "work-height=480"])
    assert (c.keep, c.window, c.prefetch, c.max_rotation_change, c.flow, c.refine, c.work_height) == (
        0.3, 8, False, None, "dis-fast", "none", 480)
    assert isinstance(c.keep, float) and isinstance(c.window, int)


@pytest.mark.parametrize("item, words", [
    ("kep=0.3", ["unknown setting 'kep'", "docs/CONFIG.md"]),
    ("keep=abc", ["keep=abc", "expected a number"]),
    ("keep=1.5", ["keep=1.5", "(0, 1]"]),
    ("window=2.5", ["window=2.5", "whole number"]),
    ("window=1", ["window=1", "at least 2"]),
    ("prefetch=maybe", ["prefetch=maybe", "true or false"]),
    ("flow=raft", ["flow=raft", "choose one of"]),
    ("refine=", ["refine", "choose one of"]),
    ("keep", ["KEY=VALUE"]),
    ("work_width=inf", ["work_width=inf", "whole number"]),
    ("max_rotation_change=nan", ["max_rotation_change=nan", "positive"]),
    ("keep=none", ["keep=none", "expected a number"]),
])
def test_a_bad_setting_is_one_clear_error(item, words):
    with pytest.raises(NfvoError) as e:
        load_config(sets=[item])
    assert "\n" not in str(e.value)
    for w in words:
        assert w in str(e.value)


def test_later_settings_win_and_files_round_trip(tmp_path):
    first = tmp_path / "a.yaml"
    first.write_text("keep: 0.3\nwindow: 8\n")
    c = load_config([str(first), "paper"], ["window=4"])
    assert (c.keep, c.window, c.scale, c.init) == (0.3, 4, "posenet", "posenet")
    again = tmp_path / "b.yaml"
    again.write_text(c.to_yaml())
    assert load_config([str(again)]) == c
    assert load_config([str(again)]).fingerprint() == c.fingerprint()


def test_every_preset_is_valid_and_named_in_the_docs():
    text = DOC.read_text()
    assert presets() == ["direct", "paper"]
    for name in presets():
        load_config([name]).validate()
        assert f"`{name}`" in text


def test_a_bad_file_says_which(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("keep: [1, 2\n")
    with pytest.raises(NfvoError, match="bad.yaml: not a readable YAML config file"):
        load_config([str(bad)])
    bad.write_text("- keep\n")
    with pytest.raises(NfvoError, match="bad.yaml: a config file holds"):
        load_config([str(bad)])
    with pytest.raises(NfvoError, match="no such config file or preset \\(presets: direct, paper\\)"):
        load_config([str(tmp_path / "missing.yaml")])


def test_every_key_is_documented_with_its_default():
    rows = {m.group(1): m.group(2) for m in re.finditer(r"^\| `(\w+)` \| `([^`]*)` \|", DOC.read_text(), re.M)}
    for f in dataclasses.fields(TrackConfig):
        assert f.name in rows, f.name
        default = yaml.safe_dump(getattr(TrackConfig(), f.name)).splitlines()[0]
        assert rows[f.name] == default, (f.name, rows[f.name], default)


def test_apply_settings_names_its_source():
    with pytest.raises(NfvoError, match="^my.yaml: setting keep=2"):
        apply_settings(TrackConfig(), {"keep": 2}, "my.yaml")


def test_dump_config_round_trips_through_the_command_line(tmp_path):
    r = CliRunner().invoke(cli, ["track", "--config", "paper", "--set", "keep=0.3", "--scale", "none",
                                 "--dump-config"])
    assert r.exit_code == 0, r.output
    dumped = tmp_path / "run.yaml"
    dumped.write_text(r.output)
    c = load_config([str(dumped)])
    assert (c.keep, c.scale, c.init, c.refine) == (0.3, "none", "posenet", "none")  # the option beat the preset
    again = CliRunner().invoke(cli, ["track", "--config", str(dumped), "--dump-config"])
    assert again.output == r.output


def test_options_not_given_leave_the_files_settings():
    r = CliRunner().invoke(cli, ["pose", "--config", "paper", "--dump-config"])
    assert r.exit_code == 0 and yaml.safe_load(r.output)["scale"] == "posenet"  # --scale's default did not win


def test_a_bad_setting_on_the_command_line_exits_2_with_one_line():
    r = CliRunner().invoke(cli, ["track", "x", "--out", "y", "--set", "keep=abc"])
    assert r.exit_code == 2
    assert r.output.strip().splitlines() == ["nfvo: error: the command line: setting keep=abc: expected a number"]


def test_the_tracking_commands_offer_what_a_user_needs():
    for command in ("track", "pose"):
        text = CliRunner().invoke(cli, [command, "--help"]).output
        options = [line for line in text.splitlines() if re.match(r"^  --", line)]
        assert len(options) <= 22, options
        assert "docs/CONFIG.md" in text
