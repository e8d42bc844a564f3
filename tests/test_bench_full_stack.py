"""Issue 14's bench figures: what they measure runs, and lands under the contract's keys.

No speed is asserted (wall-clock figures are for ``cvpp-sitl bench`` on a quiet machine); the
checks are that the full-stack measurement really flew a logged mission with a reading client,
and that the judged keys and their targets are reported.
"""

import math

from cvpp_sitl.apps import bench


def test_full_stack_measurement_flies_logs_and_serves_a_client():
    r = bench.run_full_stack(log=True, clients=2, sim_s=6.0)
    assert r["realtime_factor"] > 0.0 and math.isfinite(r["realtime_factor"])
    assert r["rss_mb"] > 20.0
    assert r["log_bytes"] > 100_000  # /plant/state alone is 213 bytes per simulated ms
    assert r["bytes_read"] > 1000 and r["clients"] == 2
    no_log = bench.run_full_stack(log=False, clients=1, sim_s=5.0)
    assert no_log["log_bytes"] == 0 and no_log["realtime_factor"] > 0.0


def test_judged_keys_and_targets():
    fake = [("run_realtime_factor", lambda: 120.0), ("run_realtime_factor_no_log", lambda: 200.0),
            ("heartbeat_after_launch_s", lambda: {"first": 0.2, "ready": 0.8}),
            ("batch_closed_loop_vehicle_s_per_s", lambda: {"1000": 9000.0}),
            ("run_rss_mb", lambda: 140.0)]
    report = bench.run_all(fake)
    assert set(bench.JUDGED) <= set(report)
    t = report["targets"]
    assert t["run_realtime_factor"]["met"] and t["ready_heartbeat_s"]["met"]
    assert not t["batch_closed_loop_vehicle_s_per_s.1000"]["met"] and t["run_rss_mb"]["met"]
    assert [k for k, _ in bench.judged_sections()][0] == "run_realtime_factor"
