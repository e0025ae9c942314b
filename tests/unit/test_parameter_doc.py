"""docs/PARAMETERS.md is generated from the settings dataclasses and must match them."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from idc_planning import settings_doc
from idc_planning.settings import setting

ROOT = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class _Inner:
    gain: float = setting(2.0, gt=0.0, le=5.0, doc="a gain | with a pipe [1/s]")
    mode: Literal["a", "b"] = setting("a", doc="which mode")


@dataclass(frozen=True)
class _Outer:
    count: int = setting(3, ge=1, doc="how many")
    names: tuple[str, ...] = setting(("x",), doc="names")
    inner: _Inner = setting(_Inner(gain=4.0))
    limit: float | None = setting(None, lt=1.0, doc="optional limit [m]")


def test_reference_is_up_to_date() -> None:
    path = ROOT / "docs" / "PARAMETERS.md"
    assert path.exists(), f"docs/PARAMETERS.md is missing; generate it with: {settings_doc.REGENERATE}"
    assert path.read_text() == settings_doc.render(), (
        f"docs/PARAMETERS.md is stale (a setting changed); regenerate it with: {settings_doc.REGENERATE}"
    )


def test_rows_flatten_nested_settings_with_the_owner_defaults_and_bounds() -> None:
    rows = {r.key: r for r in settings_doc.rows(_Outer)}
    assert list(rows) == ["count", "names", "inner.gain", "inner.mode", "limit"]
    assert (rows["count"].type, rows["count"].default, rows["count"].range) == ("int", "3", ">= 1")
    assert rows["names"].type == "list of str" and rows["names"].default == "[x]"
    # the nested default is the instance the owner holds, not the class's own default
    assert rows["inner.gain"].default == "4" and rows["inner.gain"].range == "(0, 5]"
    assert rows["inner.mode"].type == "one of a, b"
    assert rows["limit"].type == "float or null" and rows["limit"].default == "null" and rows["limit"].range == "< 1"


def test_every_catalogued_class_resolves_and_documents_the_training_preset() -> None:
    text = settings_doc.render()
    for section in settings_doc.CATALOGUE:
        assert f"## {section.title}" in text
    # TrainConfig's encoder default is the quick preset's (ego frame), not EncoderSettings()'s map frame
    line = next(x for x in text.splitlines() if x.startswith("| `encoder.frame` |"))
    assert "`ego`" in line
    # a table cell never breaks the table: pipes inside descriptions are escaped
    table = settings_doc.render((settings_doc.Section("t", "here", f"{__name__}:_Outer"),))
    assert "a gain \\| with a pipe [1/s]" in table


def test_check_mode_reports_a_stale_file(tmp_path: Path, capsys) -> None:
    out = tmp_path / "PARAMETERS.md"
    out.write_text("old\n")
    assert settings_doc.main(["--out", str(out), "--check"]) == 1
    assert settings_doc.REGENERATE in capsys.readouterr().err
    assert settings_doc.main(["--out", str(out)]) == 0
    assert settings_doc.main(["--out", str(out), "--check"]) == 0
