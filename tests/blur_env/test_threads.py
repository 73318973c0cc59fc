"""The process's shared worker threads (:mod:`blur_env.threads`)."""

import pytest

from blur_env.errors import InvalidInputError
from blur_env.threads import AUTO_MAX_THREADS, available_cores, shared_pool, thread_count


def test_auto_is_the_cores_at_hand_at_most_four():
    assert thread_count("n", "auto") == min(AUTO_MAX_THREADS, available_cores()) >= 1
    assert thread_count("n", 3) == 3 and type(thread_count("n", 3)) is int


@pytest.mark.parametrize("value, error", [(0, ValueError), (65, ValueError), ("Auto", InvalidInputError),
                                          (b"auto", InvalidInputError), (2.0, InvalidInputError),
                                          (True, InvalidInputError), (None, InvalidInputError)])
def test_bad_counts_name_their_field(value, error):
    with pytest.raises(error, match="solve_threads"):
        thread_count("solve_threads", value)


def test_one_pool_per_size_shared_by_its_users():
    assert shared_pool(3) is shared_pool(3) is not shared_pool(2)
    assert sorted(shared_pool(3).map(lambda x: x * x, range(5))) == [0, 1, 4, 9, 16]
