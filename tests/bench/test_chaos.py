"""bench.chaos's figures of one scanner: scans sent and answered, and each kill's recovery
(to the first scan after it that starts a run of five labelled)."""

from bench.chaos import scanner_figures


def test_a_scanners_figures_count_its_scans_and_time_each_recovery():
    sent = {seq: float(seq) for seq in range(20)}  # a scan a second
    answered = {seq: ("labelled", seq + 0.1) for seq in range(20) if not 5 <= seq < 8}  # 5, 6, 7 lost after the kill at 4.5 s
    answered[8] = ("dropped", 8.1)  # answered, not labelled: labels flow again from 9
    figures = scanner_figures([{"role": "router", "at": 4.5}, {"role": "hasher", "at": 18.5}], sent, answered)
    assert figures["scans_sent"] == 20 and figures["scans_answered"] == 17
    assert figures["scans_answered_share"] == 17 / 20 and figures["statuses"] == {"labelled": 16, "dropped": 1}
    assert [k["recovery_s"] for k in figures["kills"]] == [4.5, None]  # no run of five after 18.5 s
    assert figures["worst_recovery_s"] == 4.5 and figures["unrecovered"] == 1
