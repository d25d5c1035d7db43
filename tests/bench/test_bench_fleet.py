"""bench.bench_fleet's count of a sensor's answers that overtook an earlier scan's."""

from bench.bench_fleet import out_of_order


def test_an_answer_before_an_earlier_scans_answer_is_out_of_order():
    assert out_of_order([]) == 0 and out_of_order([5.0]) == 0
    assert out_of_order([1.0, 2.0, 3.0]) == 0
    assert out_of_order([1.0, 3.0, 2.0]) == 1  # the third scan's answer came before the second's
    assert out_of_order([3.0, 1.0, 2.0, 4.0]) == 2  # both after the first overtook it
