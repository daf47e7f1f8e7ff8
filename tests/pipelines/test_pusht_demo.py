"""`jlaw demo` end to end on the shipped sample (in a file of its own: the suite's longest test, which
pytest-xdist's --dist loadfile then runs beside the quick tables of test_pusht_experiments.py)."""

from jlaw_gtsam.cli import main
from jlaw_gtsam.experiments import pusht_table1, pusht_table3


def test_demo_prints_both_tables(capsys):
    assert main(["demo", "--max-windows", "2", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert pusht_table1.TITLE in out and pusht_table3.TITLE in out and "Permuted coupling control" in out
