"""Tissue-depth tables: the shipped Rhine & Moore table and 2023 T-Table, user CSVs, fallbacks and their errors."""

from __future__ import annotations

import pytest

from facerecon.fitting.landmarks import skull_landmark_ids
from facerecon.fitting.tables import TableError, load_table


def test_rhine_values_and_header():
    t = load_table("rhine1984")
    assert t.depth("g", sex="F", build="normal")[0] == 4.75
    assert t.depth("zy_L", sex="M", build="obese")[0] == 11.75
    assert t.depth("spm2_R", sex="F", build="slender")[0] == 12.0
    for key in ("source", "population", "method", "units", "uncertain", "version"):
        assert t.header[key], key
    assert t.header["units"] == "mm"
    # the three cells that differ between reproductions are flagged
    assert set(t.alternatives) == {"sci", "zy", "sbm2"}
    assert len(t.sha256) == 64


def test_ttable2023_pooled_means_sds_and_its_own_fallbacks(shared_data):
    """The 2023 T-Table: one pooled column (sex and build do not apply), an SD per pair, its licence and credit,
    and a value for every catalogue landmark, the eight it has no pair for by fallbacks it names."""
    import csv

    t = load_table("ttable2023")
    assert t.single_column and "do not apply" in t.describe()["sex_and_build"]
    g = (5.5, "ttable2023 g depth_mm")
    assert t.depth("g", sex="F", build="slender") == t.depth("g", sex="M", build="obese") == g
    assert t.depth("spm2_L", sex="F", build="normal")[0] == 26.0 and t.sd("spm2_L")[0] == 7.0
    assert "CC BY 4.0" in t.header["license"] and "Hona" in t.header["source"]
    missing = {"tr", "fe", "im", "lo", "sg", "en", "ex", "mp"}
    for name in skull_landmark_ids():
        value, source = t.depth(name, sex="F", build="normal")
        base = name.rsplit("_", 1)[0] if name.endswith(("_L", "_R")) else name
        assert source.startswith("fallback") == (base in missing), name
        assert t.sd(name) is not None, name  # the uncertainty needs an SD at every landmark
    with pytest.raises(TableError, match="no depth_mm value for landmark 'tr'.*fallbacks disabled"):
        t.depth("tr", sex="F", build="normal", allow_fallback=False)
    # Every value is the published one (the project's copy of ../shared/data/tissue-depth/ttable2023.csv).
    rows = [r for r in (shared_data / "tissue-depth" / "ttable2023.csv").read_text().splitlines()
            if not r.startswith("#")]  # fmt: skip
    published = {r["catalogue"]: r for r in csv.DictReader(rows) if r["catalogue"]}
    assert set(published) == set(t.values)
    for base, r in published.items():
        assert t.values[base]["depth_mm"] == float(r["mean_mm"]) and t.sds[base] == float(r["sd_mm"]), base


def test_missing_value_is_an_explicit_fallback_or_an_error():
    t = load_table()
    value, source = t.depth("en_L", sex="F", build="normal")
    assert value == t.depth("n", sex="F", build="normal")[0]
    assert source.startswith("fallback") and "n F_normal" in source
    with pytest.raises(TableError, match="no F_normal value for landmark 'mp_L'.*fallbacks disabled"):
        t.depth("mp_L", sex="F", build="normal", allow_fallback=False)


def test_user_csv_single_column(tmp_path):
    path = tmp_path / "mine.csv"
    path.write_text("# source: my ultrasound study\n# units: mm\nid,depth_mm\ng,5.5\nzy,7.0\nzy_L,7.4\n")
    t = load_table(csv_path=path)
    assert t.depth("g", sex="M", build="obese")[0] == 5.5  # one column: sex and build do not apply
    assert t.depth("zy_L", sex="F", build="normal")[0] == 7.4  # a side-specific value wins over the base
    assert t.depth("zy_R", sex="F", build="normal")[0] == 7.0
    assert t.header["source"] == "my ultrasound study"
    with pytest.raises(TableError, match="no depth_mm value for landmark 'pog'"):
        t.depth("pog", sex="F", build="normal")


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("", "has no rows"),
        ("landmark,value\ng,3\n", "needs a 'base' or 'id' column"),
        ("id,thickness\ng,3\n", "needs depth columns"),
        ("id,depth_mm\ng,three\n", "'three' is not a number"),
        ("id,depth_mm\ng,99\n", "outside 0-60 mm"),
    ],
)
def test_bad_user_tables(tmp_path, text, match):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(TableError, match=match):
        load_table(csv_path=path)


def test_unknown_table_and_bad_sex_build(tmp_path):
    with pytest.raises(TableError, match="unknown table 'degreef'"):
        load_table("degreef")
    t = load_table()
    with pytest.raises(TableError, match="sex must be one of F, M"):
        t.depth("g", sex="X", build="normal")
    with pytest.raises(TableError, match="build must be one of"):
        t.depth("g", sex="F", build="athletic")
    with pytest.raises(TableError, match="no such file"):
        load_table(csv_path=tmp_path / "missing.csv")


def test_a_table_that_gives_one_landmark_twice_is_refused(tmp_path):
    from facerecon.fitting.tables import TableError, load_table

    path = tmp_path / "mine.csv"
    path.write_text("id,depth_mm\ng,5.0\nn,6.0\ng,7.5\n")
    with pytest.raises(TableError, match=r"mine\.csv: row 4 repeats id 'g'; each landmark needs one row"):
        load_table(csv_path=path)
