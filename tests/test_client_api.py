"""The NumPyClient-shaped API: wrong returns raise TypeError with a correct example."""

from __future__ import annotations

import numpy as np
import pytest

from kcfed.client import NumPyClient, check_evaluate_return, check_fit_return, handle_task
from kcfed.client.api import check_parameters
from kcfed.protocol import Task

W = {"w": np.ones(3, np.float32)}


@pytest.mark.parametrize(
    "ret",
    [
        None,
        (W, 10),
        ([np.ones(3)], 10, {}),
        ({"w": [1, 2]}, 10, {}),
        (W, 0, {}),
        (W, 2.5, {}),
        (W, True, {}),
        (W, 10, {"m": [1]}),
        (W, 10, []),
    ],
)
def test_bad_fit_returns_show_an_example(ret) -> None:
    with pytest.raises(TypeError, match=r"for example:\n    return \{"):
        check_fit_return(ret)


@pytest.mark.parametrize("ret", [(None, 1, {}), ("x", 1, {}), (0.5, -1, {}), (0.5, 1)])
def test_bad_evaluate_returns_show_an_example(ret) -> None:
    with pytest.raises(TypeError, match="for example"):
        check_evaluate_return(ret)


def test_good_returns_are_normalised() -> None:
    _, n, m = check_fit_return((W, np.int64(4), {"acc": np.float32(0.5)}))
    assert n == 4 and isinstance(m["acc"], float)
    loss, n, m = check_evaluate_return((np.float64(0.25), 3, {}))
    assert loss == 0.25 and n == 3
    with pytest.raises(TypeError, match="get_parameters"):
        check_parameters([np.ones(3)])


class Client(NumPyClient):
    def __init__(self) -> None:
        self.seen = None

    def get_parameters(self, config):
        return {"w": np.zeros(3, np.float32), "private": np.zeros(2, np.float32)}

    def fit(self, parameters, config):
        self.seen = parameters
        parameters["w"] += 1.0  # writes into what it was given: must be a writable copy
        return {**parameters, "private": np.ones(2, np.float32)}, 7, {"loss": 0.1}

    def evaluate(self, parameters, config):
        return 0.5, 3, {"accuracy": 1.0}


def _task(op: str, models=None) -> Task:
    return Task(task_id="t", server_round=1, op=op, models=models or {}, timeout_s=5)


def test_fit_sends_the_delta_of_exactly_the_arrays_received() -> None:
    c = Client()
    r = handle_task(c, _task("fit", {"global": {"w": np.full(3, 2.0, np.float32)}}), "me")
    assert r.status == "ok" and r.client_id == "me"
    res = r.results["global"]
    assert res.arrays_kind == "delta" and set(res.arrays) == {"w"}  # "private" stays home
    np.testing.assert_array_equal(res.arrays["w"], 1.0)
    assert res.num_examples == 7


def test_client_errors_become_error_replies_with_the_reason() -> None:
    class Bad(Client):
        def fit(self, parameters, config):
            return [1, 2, 3]

    r = handle_task(Bad(), _task("fit", {"global": W}), "me")
    assert r.status == "error" and "TypeError" in r.error and "for example" in r.error
    r = handle_task(Client(), _task("get_parameters"), "me")
    assert r.results["global"].arrays_kind == "parameters"
    r = handle_task(Client(), _task("evaluate", {"global": W}), "me")
    assert r.results["global"].loss == 0.5 and r.results["global"].metrics == {"accuracy": 1.0}


def test_fit_delta_is_in_the_received_dtype_with_the_bits_of_the_plain_expression() -> None:
    rng = np.random.default_rng(0)
    sent = {"a": rng.standard_normal((70, 33)).astype(np.float32),
            "b": rng.standard_normal(5).astype(np.float64),
            "c": np.asarray(1.5, np.float32)}

    class F64(NumPyClient):  # returns float64 (as a torch .double() model would)
        def fit(self, parameters, config):
            return {k: np.asarray(v.astype(np.float64) * 1.1 + 0.3)
                    for k, v in parameters.items()}, 1, {}

    r = handle_task(F64(), _task("fit", {"global": sent}), "me")
    assert r.status == "ok"
    for k, old in sent.items():
        new = old.astype(np.float64) * 1.1 + 0.3
        want = (new.astype(old.dtype, copy=False) - old).astype(old.dtype)
        got = r.results["global"].arrays[k]
        assert got.dtype == old.dtype and got.shape == old.shape
        assert np.array_equal(np.ascontiguousarray(got).view(np.uint8).reshape(-1),
                              np.ascontiguousarray(want).view(np.uint8).reshape(-1))


def test_answer_task_is_handle_task_encoded_with_the_deltas_written_into_the_frame() -> None:
    from kcfed.client.runtime import answer_task
    from kcfed.protocol import decode, encode

    rng = np.random.default_rng(1)

    def sent() -> dict[str, np.ndarray]:
        return {"a": rng.standard_normal((70, 33)).astype(np.float32),
                "b": rng.standard_normal(5).astype(np.float64),
                "c": np.asarray(1.5, np.float32), "empty": np.zeros((0, 4), np.float32),
                "i": np.arange(7, dtype=np.int64)}

    class Mixed(NumPyClient):  # float64 results, and an in-place change of what it was given
        def fit(self, parameters, config):
            out = {k: np.asarray(v.astype(np.float64) * 1.1 + 0.3) for k, v in parameters.items()}
            parameters["i"] += 3
            out["i"] = parameters["i"]
            return out, 4, {"m": 1.0}

    task = _task("fit", {"global": sent(), "other": sent()})
    want = decode(encode(handle_task(Mixed(), task, "me")))
    frame = answer_task(Mixed(), task, "me")
    got = decode(frame)
    assert len(frame) == len(encode(handle_task(Mixed(), task, "me")))
    assert got.model_copy(update={"duration_s": 0, "results": {}}) == want.model_copy(
        update={"duration_s": 0, "results": {}})
    for model in ("global", "other"):
        g, w = got.results[model], want.results[model]
        assert (g.num_examples, g.metrics, g.arrays_kind) == (w.num_examples, w.metrics, "delta")
        for k, a in w.arrays.items():
            b = g.arrays[k]
            assert b.dtype == a.dtype and b.shape == a.shape and b.tobytes() == a.tobytes(), k
        np.testing.assert_array_equal(g.arrays["i"], 3)
    # non-fit tasks and errors are the plain encoding
    t = _task("evaluate", {"global": W})
    assert decode(answer_task(Client(), t, "me")).model_copy(update={"duration_s": 0}) == \
        handle_task(Client(), t, "me").model_copy(update={"duration_s": 0})
    params = decode(answer_task(Client(), _task("get_parameters"), "me")).results["global"]
    assert params.arrays_kind == "parameters" and set(params.arrays) == {"w", "private"}

    class Bad(Client):
        def fit(self, parameters, config):
            return {"w": np.ones(4, np.float32)}, 1, {}  # wrong shape

    assert decode(answer_task(Bad(), _task("fit", {"global": W}), "me")).status == "error"


def test_a_client_that_only_reads_gets_the_received_arrays_without_a_copy() -> None:
    from kcfed.client.runtime import answer_task
    from kcfed.protocol import decode, encode

    task = decode(encode(_task("fit", {"global": {"w": np.full(3, 2.0, np.float32)}})))
    sent = task.models["global"]["w"]
    assert not sent.flags.writeable  # a view of the received frame

    class Reader(NumPyClient):
        copy_parameters = False

        def fit(self, parameters, config):
            self.got = parameters["w"]
            return {"w": parameters["w"] + 1.0}, 2, {}

    class Writer(Reader):
        def fit(self, parameters, config):
            parameters["w"] += 1.0  # not allowed: it said it only reads
            return parameters, 2, {}

    r = Reader()
    reply = decode(answer_task(r, task, "me"))
    assert r.got is sent  # no copy
    np.testing.assert_array_equal(reply.results["global"].arrays["w"], 1.0)
    bad = decode(answer_task(Writer(), task, "me"))
    assert bad.status == "error" and "read-only" in bad.error
    np.testing.assert_array_equal(sent, 2.0)  # the received values are untouched
    c = Client()  # the default: a writable copy, whatever fit does with it
    handle_task(c, task, "me")
    assert c.seen["w"] is not sent and c.seen["w"].flags.writeable
