from bilateral import _rt, record


def test_c_and_python_agree_on_the_record_layout():
    assert _rt.HEADER_FIELDS == record.HEADER
    assert _rt.JOINT_FIELDS == record.JOINT
    assert _rt.MAX_JOINTS == 16


def test_index_and_names_are_consistent():
    n = 3
    names = record.column_names(n)
    assert len(names) == record.stride(n)
    assert names[record.index("v_est", "slave", 2, n)] == "slave.v_est[2]"
    assert names[record.index("t")] == "t"
