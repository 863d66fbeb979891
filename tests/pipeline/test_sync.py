import json

import numpy as np
import pytest

from emdb_core.geometry.rotations import continuous_quaternions
from emdb_core.io.audio import read_wav
from emdb_core.io.em_log import EMLog, read_em_log
from emdb_core.io.record3d import R3DReader
from emdb_core.sync.clap import ClapNotFoundError, audio_clap, clock_offset, em_clap
from emdb_core.sync.resample import resample_to_frames


def _seq(sim):
    seqs = sorted(sim.out.glob("P0/[0-9][0-9]_*"))
    assert len(seqs) == 2  # a pattern that matches nothing must not pass the tests below
    return seqs


def test_clock_offset_within_5ms(sim):
    errs = []
    for seq in _seq(sim):
        truth = json.loads((sim.gt_out / "P0" / seq.name / "truth.json").read_text())
        audio, rate = read_wav(seq / "audio.wav")
        sync = clock_offset(audio, rate, read_em_log(seq / "em.parquet"))
        errs.append(abs(sync.offset_s - truth["clock_offset_s"]))
        assert sync.confidence > 15
    assert np.median(errs) <= 0.005 and max(errs) <= 1 / 30, errs


def test_clap_signals_align_on_the_phone_clock(sim):
    from emdb_core.sync.streams import clap_signals, sync_sequence

    streams = sync_sequence(_seq(sim)[0])
    (t_audio, audio), (t_em, em) = clap_signals(streams)
    assert max(abs(t_audio - streams.sync.audio.time_s).max(), abs(t_em - streams.sync.audio.time_s).max()) < 0.4
    assert abs(t_audio[np.argmax(audio)] - t_em[np.argmax(em)]) < 0.05  # the two peaks within 50 ms
    assert streams.keypoints.keypoints.shape == (150, 25, 3)


def test_no_clap_is_an_error():
    rng = np.random.default_rng(0)
    with pytest.raises(ClapNotFoundError, match="no clap"):
        audio_clap(rng.normal(0, 0.01, 16000 * 4), 16000)
    t = np.arange(0, 5, 1 / 60)
    n = len(t)
    log = EMLog(np.repeat(t, 2), np.tile([0, 1], n).astype(np.int16), rng.normal(0, 0.005, (2 * n, 3)) + 0.3,
                np.tile([1.0, 0, 0, 0], (2 * n, 1)), ["left_wrist", "right_wrist"])
    with pytest.raises(ClapNotFoundError, match="no clap in the first"):
        em_clap(log)


def test_resampling_keeps_gaps_missing_and_interpolates(sim):
    seq = _seq(sim)[1]
    truth = json.loads((sim.gt_out / "P0" / seq.name / "truth.json").read_text())
    log = read_em_log(seq / "em.parquet")
    n = R3DReader(seq / "phone.r3d").n_frames
    synced = resample_to_frames(log, truth["clock_offset_s"], np.arange(n) / 30.0, max_gap_s=0.05)
    assert synced.p.shape == (n, 12, 3) and synced.valid.shape == (n, 12)
    assert 0.0 < synced.missing_fraction < 0.2  # burst losses longer than 50 ms stay missing
    assert np.all(np.isnan(synced.p[~synced.valid])) and np.all(np.isfinite(synced.p[synced.valid]))
    q = synced.q_wxyz
    both = synced.valid[1:] & synced.valid[:-1]
    assert np.all(np.sum(q[1:] * q[:-1], axis=-1)[both] > 0)  # sign-continuous
    R = synced.R[synced.valid]
    assert np.allclose(R @ np.swapaxes(R, 1, 2), np.eye(3), atol=1e-9)


def test_resampling_is_exact_on_linear_motion():
    t = np.arange(0, 2, 1 / 60) + 0.003
    p = np.stack([t, 2 * t, -t], axis=1)
    ang = 0.5 * t
    q = np.stack([np.cos(ang / 2), np.zeros_like(t), np.sin(ang / 2), np.zeros_like(t)], axis=1)
    log = EMLog(t + 10.0, np.zeros(len(t), np.int16), p, q, ["s"])
    frames = np.arange(0.1, 1.8, 1 / 30)
    out = resample_to_frames(log, 10.0, frames)
    assert np.allclose(out.p[:, 0], np.stack([frames, 2 * frames, -frames], 1), atol=1e-12)
    assert np.allclose(out.q_wxyz[:, 0, 2], np.sin(0.25 * frames), atol=1e-9)
    flipped = continuous_quaternions(np.array([[1.0, 0, 0, 0], [-0.99, 0.1, 0, 0]]))
    assert flipped[1, 0] > 0
