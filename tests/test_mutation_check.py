"""Three of tests/mutation_check.py's deliberate breaks, in the suite: each makes its fault-matrix
test fail, and the same test passes through the same plugin with no break applied (so the
failure is the break's)."""
from mutation_check import CHECKS, run_checks, run_one
from mutations import MUTATIONS

SAMPLE = [("stop-one-cycle-late", "tests/test_faults.py::test_drive_fault_stops_within_one_cycle[emcy]"),
          ("brakes-never-commanded", "tests/test_faults.py::test_heartbeat_loss_stops"),
          ("send-errors-swallowed", "tests/test_faults.py::test_bus_send_failure_stops_without_escaping[queue-full]")]


def test_every_check_names_a_known_break_and_covers_the_fault_matrix():
    assert all(m in MUTATIONS for m, _ in CHECKS)
    covered = {t.split("::")[1].split("[")[0] for _, t in CHECKS if t.startswith("tests/test_faults.py")}
    import test_faults
    matrix = {n for n in dir(test_faults) if n.startswith("test_")}
    assert matrix <= covered, matrix - covered
    assert set(SAMPLE) <= set(CHECKS)


def test_three_breaks_make_their_tests_fail():
    outcomes = run_checks(SAMPLE, workers=2)
    assert [o.failed for o in outcomes] == [True, True, True], [(o.mutation, o.returncode, o.tail) for o in outcomes]
    assert run_one("", SAMPLE[1][1]).returncode == 0          # no break: the plugin alone changes nothing
