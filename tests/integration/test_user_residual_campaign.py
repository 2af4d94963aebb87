"""A campaign on a user's residual N_dr named as ``models = "module:function"`` in the campaign file
gives the report the shipped pair gives on the same scene: the same sections and tables, every run
done, the user's networks' windows attacked with the test generator's coverage on them."""

from __future__ import annotations

import csv
import re
from pathlib import Path

import pytest

from wamival.campaign.store import load_store
from wamival.cli import main

DATA = Path(__file__).parents[1] / "data"

#: the user's function: their residual pair (tests/data/user_pair.py) with the weights they trained
USER_MODULE = '''
from safetensors.torch import load_file

import user_pair


def make():
    dr, lp = user_pair.make_pair()
    dr.load_state_dict(load_file({dr!r}))
    lp.load_state_dict(load_file({lp!r}))
    return dr, lp
'''


def _campaign(tmp_path: Path, scene: Path, name: str, models_line: str) -> Path:
    toml = tmp_path / f"{name}.toml"
    toml.write_text(f'scene = "{scene}"\n{models_line}targets = 1\nstart_frame = 6\nsteps = 6\n'
                    "starts = [2]\nlengths = [1, 2]\nthresholds = [5.0]\nattack_budgets = [0.3]\n",
                    encoding="utf-8")
    out = tmp_path / name
    assert main(["campaign", str(toml), "--out", str(out), "--workers", "1"]) == 0
    assert main(["report", str(out)]) == 0
    return out


def _report(out: Path, capsys: pytest.CaptureFixture) -> tuple[Path, str]:
    index = Path(capsys.readouterr().out.split("report: ")[-1].strip())
    return index.parent, index.read_text(encoding="utf-8")


def _sections(page: str) -> list[str]:
    return re.findall(r"<h[23]>([^<(]*)", page)


@pytest.mark.slow
def test_a_campaign_on_a_user_residual_ndr_reports_like_the_shipped_pair(
    scene_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.syspath_prepend(str(DATA))
    monkeypatch.syspath_prepend(str(tmp_path))
    models = tmp_path / "trained"
    assert main(["--set", "cnn.threads=1", "train", str(scene_dir), "--out", str(models), "--epochs", "1",
                 "--architecture", "user_pair:make_pair"]) == 0
    (tmp_path / "my_pair.py").write_text(
        USER_MODULE.format(dr=str(models / "dr.safetensors"), lp=str(models / "lp.safetensors")),
        encoding="utf-8")
    capsys.readouterr()

    shipped = _campaign(tmp_path, scene_dir, "shipped", "")
    shipped_dir, shipped_page = _report(shipped, capsys)
    user = _campaign(tmp_path, scene_dir, "user", 'models = "my_pair:make"\n')
    user_dir, user_page = _report(user, capsys)

    with load_store(user / "results.sqlite") as store:
        records = store.records()
    with load_store(shipped / "results.sqlite") as store:
        n_shipped = len(store.records())
    assert len(records) == n_shipped == 2 and all(r.ok for r in records)
    # the residual N_dr's windows were attacked (0.3: within 0.1 this briefly trained network resists),
    # with the test generator's coverage on them
    attacks = [a for r in records for f in r.extra["frames"] for a in f["attacks"]]
    assert any(a["net"] == "dr" and a["result"] == "ok" for a in attacks)
    assert any(r.n_perturbed > 0 for r in records)
    assert all(r.coverage is not None for r in records if r.n_perturbed)
    nets = {k for r in records for k in r.extra.get("coverage_by_net", {})}
    assert nets and nets <= {"dr", "lp"}

    assert _sections(user_page) == _sections(shipped_page)
    assert "Q1" in user_page and "Q2" in user_page
    assert sorted(p.name for p in user_dir.glob("*.csv")) == sorted(p.name for p in shipped_dir.glob("*.csv"))
    for table in ("runs.csv", "coverage.csv"):
        with (user_dir / table).open() as a, (shipped_dir / table).open() as b:
            assert next(csv.reader(a)) == next(csv.reader(b)), table
