"""The package as a user gets it: whole, with what it needs at run time. `make test` runs the tests marked
`installed` twice: against the source tree (editable install) and against the non-editable copy in
build/installed, which is what `pip install facerecon` puts on a machine."""

from __future__ import annotations

from pathlib import Path

import pytest

RUN_TIME_FILES = [
    "samples/vhf/vhf_head_1mm.mha", "samples/vhf/CREDIT.md", "samples/vhf/skull_landmarks.mrk.json",
    "template/template.json", "template/ict_head_skin.npz", "template/LICENSE", "template/CREDIT.md",
    "skull_atlas/skull_atlas.npz", "skull_atlas/LICENSE", "skull_atlas/CREDIT.md", "tables/rhine_moore_1984.csv",
    "tables/fallbacks.csv", "landmarks/catalogue.csv",
]  # fmt: skip


@pytest.mark.installed
def test_the_package_under_test_is_whole_and_ships_its_resources(capsys):
    import facerecon.cli
    import facerecon.fitting
    import facerecon.report
    import facerecon.resources
    import facerecon.session
    import facerecon.volume

    root = Path(facerecon.__file__).resolve().parent.parent
    with capsys.disabled():
        print(f"\nfacerecon under test: {Path(facerecon.__file__).parent}")
    for mod in (facerecon.cli, facerecon.session, facerecon.report, facerecon.fitting, facerecon.volume,
                facerecon.resources):  # fmt: skip
        assert Path(mod.__file__).resolve().is_relative_to(root), mod  # one copy, not a mix of two
    res = Path(facerecon.resources.__file__).parent
    missing = [f for f in RUN_TIME_FILES if not (res / f).is_file()]
    assert missing == []
