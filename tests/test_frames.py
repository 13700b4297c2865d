"""Rendered frames in MCAP recordings: PNG encoding, foxglove.CompressedImage messages, and the
--record-frames path through a real MuJoCo env (software rendering with OSMesa)."""

from __future__ import annotations

import base64
import os
import sqlite3
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest

from storage.images import COMPRESSED_IMAGE_SCHEMA, IMAGE_TOPIC, decode_png, encode_png
from storage.recording import EpisodeRecorder, iter_messages, read_summary


def test_png_roundtrip_and_signature() -> None:
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 256, size=(7, 5, 3), dtype=np.uint8)
    data = encode_png(frame)
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert data[12:16] == b"IHDR" and int.from_bytes(data[16:20], "big") == 5  # width
    np.testing.assert_array_equal(decode_png(data), frame)
    # The IDAT payload is the filtered scanlines, zlib-compressed: check it independently.
    start = data.index(b"IDAT") + 4
    length = int.from_bytes(data[start - 8 : start - 4], "big")
    raw = zlib.decompress(data[start : start + length])
    assert len(raw) == 7 * (1 + 5 * 3)


def test_frames_are_compressed_image_messages(tmp_path: Path) -> None:
    frame = np.zeros((4, 6, 3), dtype=np.uint8)
    frame[1, 2] = (255, 10, 0)
    with EpisodeRecorder(tmp_path / "e.mcap", {"run_id": "1"}) as recorder:
        recorder.log_step(0, np.zeros(2), 0, 0.0, False, False)
        recorder.log_frame(0, frame)
    summary = read_summary(tmp_path / "e.mcap")
    assert summary.message_counts[IMAGE_TOPIC] == 1
    assert summary.schemas[IMAGE_TOPIC] == COMPRESSED_IMAGE_SCHEMA["title"] == "foxglove.CompressedImage"
    ((_, message),) = list(iter_messages(tmp_path / "e.mcap", IMAGE_TOPIC))
    assert message["format"] == "png" and set(message["timestamp"]) == {"sec", "nsec"}
    np.testing.assert_array_equal(decode_png(base64.b64decode(message["data"])), frame)


def osmesa_renders() -> bool:
    probe = (
        "import gymnasium as gym; e = gym.make('InvertedPendulum-v5', render_mode='rgb_array');"
        "e.reset(seed=0); assert e.render().shape[2] == 3"
    )
    env = {**os.environ, "MUJOCO_GL": "osmesa"}
    return (
        subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, timeout=120).returncode
        == 0
    )


def test_record_frames_through_the_cli(tmp_path: Path) -> None:
    if not osmesa_renders():
        pytest.skip("MuJoCo cannot render with MUJOCO_GL=osmesa here (Debian: apt-get install libosmesa6)")
    db = tmp_path / "frames.db"
    cmd = [
        sys.executable,
        "-m",
        "pnoise_cli",
        "train",
        "--agent",
        "ddpg",
        "--explore",
        "gaussian",
        "--env",
        "InvertedPendulum-v5",
        "--steps",
        "200",
        "--set",
        "eval_every_steps=200",
        "--set",
        "eval_episodes=2",
        "--record",
        "first-last",
        "--record-frames",
        "--db",
        str(db),
        "--quiet",
    ]
    proc = subprocess.run(
        cmd, capture_output=True, text=True, timeout=300, env={**os.environ, "MUJOCO_GL": "osmesa"}
    )
    assert proc.returncode == 0, proc.stderr
    recordings = sorted((tmp_path / "frames-data" / "runs" / "1").glob("eval-*.mcap"))
    assert len(recordings) == 2
    for path in recordings:
        counts = read_summary(path).message_counts
        assert counts[IMAGE_TOPIC] == counts["/episode/step"] > 0
        _, message = next(iter_messages(path, IMAGE_TOPIC))
        image = decode_png(base64.b64decode(message["data"]))
        assert image.ndim == 3 and max(image.shape[:2]) <= 320 and image.std() > 0  # a real picture


def test_record_frames_refused_for_the_chain(tmp_path: Path) -> None:
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "pnoise_cli",
            "train",
            "--record",
            "all",
            "--record-frames",
            "--db",
            str(tmp_path / "x.db"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip() == "error: Chain-v0 renders no frames; --record-frames needs a MuJoCo env"
    assert not (tmp_path / "x.db").exists()


def test_atari_recordings_carry_the_game_screen_without_record_frames(tmp_path: Path) -> None:
    """On Atari `--record` alone stores every recorded step's screen as foxglove.CompressedImage
    (the issue's "watch a game in Foxglove"); no GL backend is involved, the emulator renders."""
    proc = subprocess.run(
        [sys.executable, "-m", "pnoise_cli", "train", "--agent", "dqn", "--explore", "param",
         "--env", "Breakout", "--episodes", "1", "--set", "agent.buffer_size=1000", "--record", "train:all",
         "--db", str(tmp_path / "atari.db"), "--quiet"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    (path,) = sorted((tmp_path / "atari-data" / "runs" / "1").glob("train-*.mcap"))
    counts = read_summary(path).message_counts
    # One whole game (episodes the budget cuts short are not stored, so a step budget would record none).
    with sqlite3.connect(tmp_path / "atari.db") as con:
        (length,) = con.execute("SELECT length FROM episodes WHERE phase = 'train'").fetchone()
    assert counts[IMAGE_TOPIC] == counts["/episode/step"] == length > 100
    _, message = next(iter_messages(path, IMAGE_TOPIC))
    assert message["format"] == "png"
    image = decode_png(base64.b64decode(message["data"]))
    assert image.shape == (210, 160, 3) and image.std() > 0  # the full ALE screen, in colour
