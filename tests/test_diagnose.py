"""Using a kept model on the client side: diagnose, export (ONNX, TorchScript), history."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from kcfed.client.cli import app
from kcfed.client.diagnose import Diagnosis, diagnose, recording_rng
from kcfed.client.export import build_runtime_module, export_model, stratified_indices
from kcfed.client.fault import FaultDiagnosisClient
from kcfed.client.history import client_history, plot_history
from kcfed.data import STATES, images_from_data, read_run, to_image, write_synthetic_factory
from kcfed.errors import DataError
from kcfed.nn import load_model, predict_proba

runner = CliRunner()


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, FaultDiagnosisClient, list]:
    """A synthetic factory whose client trained three rounds (kept model in its folder)."""
    root = write_synthetic_factory(tmp_path_factory.mktemp("f") / "factory", runs_per_state=8,
                                   seed=1, difficulty=6.0)
    client = FaultDiagnosisClient(root, augment=4)
    params = client.get_parameters({})
    metrics = []
    for r in (1, 2, 3):
        params, _, m = client.fit(params, {"server_round": r, "local_epochs": 1})
        metrics.append(m)
    return root, client, metrics


def _test_files(root: Path, client: FaultDiagnosisClient) -> list[Path]:
    return [root / "runs" / key for key in client.dataset.test_keys]


def test_diagnose_agrees_with_the_clients_own_test_accuracy(trained) -> None:
    root, client, _ = trained
    best = client.best_model_path
    _, _, meta = load_model(best)
    files = _test_files(root, client)
    results = diagnose(best, files)
    assert [Path(d.path) for d in results] == files
    assert all(isinstance(d, Diagnosis) and d.ok and d.draws == 16 for d in results)
    assert all(d.expected == f.parent.name for d, f in zip(results, files, strict=True))
    run_acc = np.mean([d.correct for d in results])
    # the kept model's test accuracy is per augmented image; averaging draws per run can only
    # help a model that is right on most draws of a run
    assert meta["accuracy"] >= 0.85
    assert run_acc >= meta["accuracy"] - 1 / len(files), (run_acc, meta["accuracy"])
    # the client's own test images of each run, averaged the same way, give the same answer
    ds = client.dataset
    from kcfed.client.diagnose import load_diagnosis_model

    model, stats, _ = load_diagnosis_model(best)
    assert stats.equals(ds.stats)
    probs = predict_proba(model, ds.x_test)
    for i, d in enumerate(results):
        mine = probs[ds.test_run_ids == i].mean(axis=0)
        assert STATES[int(mine.argmax())] == d.state
    # probabilities: a distribution over the four states, the top one reported
    for d in results:
        assert abs(sum(d.probabilities.values()) - 1) < 1e-5
        assert d.probability == max(d.probabilities.values())
        assert d.state_name and json.loads(d.json_line())["state"] == d.state


def test_diagnose_is_deterministic_and_uses_the_models_stats(trained, tmp_path) -> None:
    root, client, _ = trained
    f = _test_files(root, client)[0]
    a = diagnose(client.best_model_path, [f], seed=3)[0]
    b = diagnose(client.best_model_path, [f], seed=3)[0]
    assert a == b
    # what it computes, by hand: draws of the recording normalised with the model's stats
    from kcfed.client.diagnose import load_diagnosis_model

    model, stats, _ = load_diagnosis_model(client.best_model_path)
    data = read_run(f)
    x = images_from_data(data, stats, draws=16, rng=recording_rng(data, 3))
    want = predict_proba(model, x).astype(np.float64).mean(axis=0)
    np.testing.assert_allclose([a.probabilities[s] for s in STATES], want, rtol=1e-6)


def test_diagnose_folders_and_bad_recordings(trained, tmp_path) -> None:
    root, client, _ = trained
    results = diagnose(client.best_model_path, [root])  # the whole factory folder
    assert len(results) == 32 and all(d.ok for d in results)  # kcfed-client/ is skipped
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "wrong.csv").write_text("q1,q2\n1,2\n")
    np.savez(bad / "short.npz", data=np.zeros((50, 12), np.float32))
    np.savez(bad / "channels.npz", data=np.zeros((300, 10), np.float32))
    (bad / "notes.txt").write_text("hello")
    paths = [bad / "wrong.csv", bad / "short.npz", bad / "channels.npz", bad / "notes.txt"]
    with pytest.raises(DataError, match="missing channel"):
        diagnose(client.best_model_path, paths)
    out = diagnose(client.best_model_path, paths, errors="report")
    errors = [d.error for d in out]
    assert all(e and "\n" not in e for e in errors)
    assert "missing channel" in errors[0] and "too short" in errors[1]
    assert "12 channels" in errors[2] and "unknown run file type" in errors[3]
    with pytest.raises(DataError, match="does not exist"):
        diagnose(tmp_path / "nope.npz", paths)
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match=r"no \.npz or \.csv"):
        diagnose(client.best_model_path, [tmp_path / "empty"])


def test_diagnose_cli_table_json_and_errors(trained, tmp_path) -> None:
    root, client, _ = trained
    files = [str(f) for f in _test_files(root, client)[:3]]
    res = runner.invoke(app, ["diagnose", "--data", str(root), *files])
    assert res.exit_code == 0, res.output
    assert "labelled recordings diagnosed" in res.output
    res = runner.invoke(app, ["diagnose", "--model", str(client.best_model_path), "--json",
                              *files])
    assert res.exit_code == 0, res.output
    lines = [json.loads(x) for x in res.stdout.splitlines()]
    assert [x["path"] for x in lines] == files and all(x["state"] in STATES for x in lines)
    np.savez(tmp_path / "short.npz", data=np.zeros((50, 12), np.float32))
    res = runner.invoke(app, ["diagnose", "--model", str(client.best_model_path),
                              files[0], str(tmp_path / "short.npz")])
    assert res.exit_code == 1
    assert "error: " in res.output and "run too short: 50 samples" in res.output
    res = runner.invoke(app, ["diagnose", files[0]])
    assert res.exit_code == 2 and "give --model" in res.output


def test_runtime_modules_match_the_torch_pipeline(trained) -> None:
    root, client, _ = trained
    model, stats, _ = build_runtime_module(client.best_model_path, "window")
    data = read_run(_test_files(root, client)[0])
    rng = np.random.default_rng(0)
    windows = data[np.stack([np.sort(rng.choice(len(data), 1296)) for _ in range(3)])]
    images = to_image(stats.normalise(windows))[:, None]
    with torch.no_grad():
        got = model.images(torch.from_numpy(windows)).numpy()
    np.testing.assert_allclose(got, images, atol=1e-5)
    rec, _, _ = build_runtime_module(client.best_model_path, "recording", draws=5)
    for t in (120, 157, 1299, 4001):
        idx = rec.indices(torch.zeros(t, 12)).numpy().reshape(5, 1296)
        assert np.array_equal(idx, stratified_indices(t, 5))
        assert idx.min() >= 0 and idx.max() < t and (np.diff(idx, axis=1) >= 0).all()
    with torch.no_grad():
        p = rec(torch.from_numpy(np.array(data))).numpy()
        w = model(torch.from_numpy(data[stratified_indices(len(data), 5)])).numpy()
    np.testing.assert_allclose(p[0], w.mean(axis=0), rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("inp", ["recording", "window", "image"])
def test_onnx_export_gives_the_torch_predictions(trained, tmp_path, inp) -> None:
    ort = pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript")
    root, client, _ = trained
    out, spec_path = export_model(client.best_model_path, tmp_path / "m.onnx", input=inp)
    spec = json.loads(spec_path.read_text())
    assert spec["input"]["name"] == inp and spec["states"] == list(STATES)
    assert spec["normalisation"]["built_in"] == (inp != "image")
    module, stats, _ = build_runtime_module(client.best_model_path, inp)
    np.testing.assert_allclose(spec["normalisation"]["mean"], stats.mean, rtol=1e-6)
    session = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    assert [i.name for i in session.get_inputs()] == [inp]
    files = _test_files(root, client)
    for f in files:
        data = read_run(f)
        if inp == "recording":
            x = np.ascontiguousarray(data)
        else:
            x = data[stratified_indices(len(data), 4)]
            if inp == "image":
                x = to_image(stats.normalise(x))[:, None]
        got = session.run(None, {inp: x})[0]
        with torch.no_grad():
            want = module(torch.from_numpy(x)).numpy()
        np.testing.assert_allclose(got, want, atol=1e-5)
        assert got.argmax(axis=1).tolist() == want.argmax(axis=1).tolist()
    if inp == "recording":  # and the exported model diagnoses like the torch one
        agree = [
            STATES[int(session.run(None, {"recording": np.ascontiguousarray(read_run(f))})[0]
                       .argmax())] == d.state
            for f, d in zip(files, diagnose(client.best_model_path, files), strict=True)
        ]
        assert np.mean(agree) >= 0.85, agree


def test_torchscript_export_cli(trained, tmp_path) -> None:
    root, client, _ = trained
    out = tmp_path / "m.pt"
    res = runner.invoke(app, ["export", "--data", str(root), "--format", "torchscript",
                              "--out", str(out)])
    assert res.exit_code == 0, res.output
    loaded = torch.jit.load(str(out))
    module, _, _ = build_runtime_module(client.best_model_path, "recording")
    data = torch.from_numpy(np.array(read_run(_test_files(root, client)[1])))
    with torch.no_grad():
        np.testing.assert_allclose(loaded(data).numpy(), module(data).numpy(), atol=1e-6)
    assert json.loads(out.with_suffix(".json").read_text())["file_format"] == "torchscript"
    res = runner.invoke(app, ["export", "--data", str(root), "--format", "tflite",
                              "--out", str(out)])
    assert res.exit_code == 2 and "--format must be one of onnx, torchscript" in res.output


def test_history_confusion_matrix_is_the_kept_models_accuracy(trained, tmp_path) -> None:
    root, client, metrics = trained
    h = client_history(root)  # the split settings are read from the kept model (augment 4)
    assert h.model_meta["split"]["augment"] == 4
    assert [r.round for r in h.rounds] == [1, 2, 3]
    assert [r.test for r in h.rounds] == [m["test_accuracy"] for m in metrics]
    assert [r.best for r in h.rounds] == [m["best_test_accuracy"] for m in metrics]
    assert h.fingerprint_matches is True
    assert h.confusion is not None and h.confusion.sum() == len(client.dataset.y_test)
    assert h.accuracy == pytest.approx(client.best_accuracy, abs=1e-9)
    assert client_history(root, augment=5).fingerprint_matches is False
    png = plot_history(h, tmp_path / "h.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    res = runner.invoke(app, ["history", "--data", str(root), "--plot",
                              str(tmp_path / "cli.png")])
    assert res.exit_code == 0, res.output
    assert "best (A_max)" in res.output and "true \\ predicted" in res.output
    assert (tmp_path / "cli.png").exists()
    res = runner.invoke(app, ["history", "--data", str(root), "--augment", "4", "--json"])
    assert json.loads(res.stdout)["accuracy"] == pytest.approx(h.accuracy)
    res = runner.invoke(app, ["history", "--data", str(tmp_path)])
    assert res.exit_code == 1 and "has this client trained?" in res.output
