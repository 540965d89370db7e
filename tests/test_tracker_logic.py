"""Tracker pieces added for issue 6's accuracy work: the dilated BA probability, keyframes that ignore flow on
dynamic pixels, constant-velocity pose starts, and non-keyframes linked to the keyframes on both sides."""

import cv2
import numpy as np
import pytest
import torch

from dlrecon.config import TrackConfig
from dlrecon.geometry import se3
from dlrecon.geometry.camera import Intrinsics
from dlrecon.probability.pixel import dilate_probability, guarded_weight
from dlrecon.tracking.keyframes import flow_magnitude
from dlrecon.tracking.tracker import Tracker, TrackInputs

W, H = 160, 120


def _texture(shape=(H + 40, W + 200), seed=0):
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.integers(0, 255, shape).astype(np.uint8), (0, 0), 2.0)
    return cv2.cvtColor(cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX), cv2.COLOR_GRAY2RGB)


def _inputs(count, shift_per_frame=3):
    tex = _texture()
    frames = [np.ascontiguousarray(tex[20:20 + H, 10 + shift_per_frame * i:10 + shift_per_frame * i + W]) for i in range(count)]
    return TrackInputs(count, np.arange(count) / 15.0, Intrinsics(150.0, 150.0, 79.5, 59.5, W, H), lambda i: frames[i])


def _tracker(**overrides):
    cfg = TrackConfig(long_side=W, **overrides)
    return Tracker(cfg, _inputs(2))


def test_dilated_probability_grows_a_mover_by_the_radius():
    P = np.zeros((H, W), np.float32)
    P[60, 80] = 0.9
    grown = dilate_probability(P, 5)
    ys, xs = np.nonzero(grown > 0)
    assert grown.max() == pytest.approx(0.9)
    assert np.hypot(ys - 60, xs - 80).max() == pytest.approx(5.0, abs=0.5)
    np.testing.assert_array_equal(dilate_probability(P, 0), P)
    # the tracker's radius is `prob_dilation` tracking pixels, here the ingest resolution
    np.testing.assert_array_equal(_tracker(prob_dilation=5.0)._dilated(P), grown)


def test_flow_on_dynamic_pixels_does_not_make_a_keyframe():
    flow = np.zeros((H, W, 2), np.float32)
    flow[..., 0] = 2.0
    flow[:, : int(0.6 * W), 0] = 20.0    # a walker close to the camera covers 60% of the image
    conf = np.ones((H, W), np.float32)
    static = np.ones((H, W), np.float32)
    static[:, : int(0.6 * W)] = 0.05      # 1 - P_k of the last keyframe: the walker is dynamic
    assert flow_magnitude(flow, conf) == pytest.approx(20.0)
    assert flow_magnitude(flow, conf * static) == pytest.approx(2.0)


def test_flow_magnitude_is_the_median_length_of_the_confident_flow():
    rng = np.random.default_rng(3)
    for shape in [(7, 9), (8, 8), (31, 40)]:   # odd and even counts of confident pixels
        flow = rng.normal(0.0, 4.0, (*shape, 2)).astype(np.float32)
        conf = rng.uniform(0.0, 1.0, shape).astype(np.float32)
        expected = np.median(np.linalg.norm(flow, axis=-1)[conf > 0.5])
        assert flow_magnitude(flow, conf) == expected
    assert flow_magnitude(flow, np.zeros(shape, np.float32)) == float("inf")   # confident nowhere


def test_constant_velocity_start_continues_the_last_motion_over_the_frame_gap():
    tr = _tracker()
    step = se3.exp(torch.tensor([0.1, 0.0, 0.02, 0.0, 0.01, 0.0], dtype=torch.float64))
    tr.poses = [torch.eye(4, dtype=torch.float64), step]
    tr.kf_frames = [0, 2, 6]                          # k = 2 comes twice the gap after k = 1
    static, velocity = tr._pose_starts(2)
    torch.testing.assert_close(static, step)
    torch.testing.assert_close(velocity, step @ step @ step)


def test_non_keyframes_are_linked_to_the_keyframes_before_and_after_them():
    inputs = _inputs(24)
    tr = Tracker(TrackConfig(long_side=W, keyframe_max_gap=5, global_iters=0), inputs)
    res = tr.run()
    assert np.isfinite(res.cam_to_world).all() and len(res.keyframes) >= 3
    kf = res.keyframes
    for t in range(inputs.count):
        if t in kf:
            continue
        links = [a for a, _, _ in tr.links[t]]
        before = max(k for k, f in enumerate(kf) if f < t)
        after = [k for k, f in enumerate(kf) if f > t]
        assert links == [before] + after[:1], (t, links)


def test_guarded_weight_keeps_the_stillest_cells_when_p_calls_everything_dynamic():
    prob = np.linspace(0.0, 0.5, 11)                           # a trusted P: weights as (1 - P)^2
    np.testing.assert_allclose(guarded_weight(prob, 2.0, 0.1), (1 - prob) ** 2)
    prob = np.array([0.99, 0.95, 0.97, 0.9, 0.99, 0.98, 0.96, 0.99, 0.97, 0.92])
    w = guarded_weight(prob, 4.0, 0.2)                         # (1 - P)^4 sums to ~0: the 2 stillest cells count
    assert w[3] == 1.0 and w[9] == 1.0
    others = np.delete(np.arange(10), [3, 9])
    np.testing.assert_allclose(w[others], (1 - prob[others]) ** 4)
    np.testing.assert_allclose(guarded_weight(prob, 4.0, 0.0), (1 - prob) ** 4)   # 0: no guard


def test_grid_pool_is_the_block_mean_for_any_channel_count():
    from dlrecon.tracking.grid import Grid

    g = Grid(20, 13, 4)   # a ragged border: 5 x 3 cells, the last row and column of pixels dropped
    rng = np.random.default_rng(0)
    for shape in [(13, 20), (13, 20, 2), (13, 20, 6)]:
        field = rng.random(shape).astype(np.float32)
        crop = field[:12, :20].astype(np.float64)
        want = crop.reshape(3, 4, 5, 4, *shape[2:]).mean((1, 3)).reshape(15, *shape[2:])
        assert np.allclose(g.pool(field), want, atol=1e-12)
    assert g.pool(np.arange(13 * 20, dtype=float).reshape(13, 20))[0] == np.mean([0, 1, 2, 3, 20, 21, 22, 23, 40, 41, 42, 43, 60, 61, 62, 63])


def test_flow_pool_gives_the_flows_of_one_dis_and_passes_errors_on():
    from dlrecon.flow.dis import DisFlow, FlowPool
    rng = np.random.default_rng(0)
    a = cv2.GaussianBlur(rng.integers(0, 255, (60, 80), dtype=np.uint8), (0, 0), 2.0)
    b = np.roll(a, 2, axis=1)
    ref = DisFlow("medium")(a, b)
    assert abs(float(np.median(ref[10:-10, 10:-10, 0])) - 2.0) < 0.3   # the shift the images have
    for workers in (1, 2):
        pool = FlowPool(workers)
        futs = [pool.submit_flow("medium", a, b) for _ in range(4)]
        for fut in futs:
            np.testing.assert_array_equal(fut.result(), ref)
        bad = pool.submit_flow("medium", a, b[:30])   # images of different sizes: OpenCV raises
        with pytest.raises(cv2.error):
            bad.result()
        pool.close()


def test_flow_pool_runs_the_lowest_priority_number_first_and_cancels_what_waits_on_close():
    import threading

    from dlrecon.flow.dis import FlowPool
    pool = FlowPool(2)
    gate, other, order = threading.Event(), threading.Event(), []
    blockers = [pool.submit(gate.wait), pool.submit(other.wait)]   # both workers busy
    late = [pool.submit(order.append, name, priority=p) for name, p in [("ahead-1", 2), ("needed", 1), ("ahead-2", 2), ("urgent", 0)]]
    gate.set()                                               # one worker takes the queue, one task at a time
    for fut in late:
        fut.result(timeout=10)
    other.set()
    blockers[1].result(timeout=10)
    assert order == ["urgent", "needed", "ahead-1", "ahead-2"]   # equal priorities keep their order
    gate.clear()
    running = [pool.submit(gate.wait) for _ in range(2)]
    waiting = pool.submit(order.append, "never")
    threading.Timer(0.2, gate.set).start()
    pool.close()                                            # waits for the running tasks, drops the queued one
    assert waiting.cancelled() and all(f.done() for f in running) and "never" not in order


def test_read_ahead_waits_for_p_k_then_starts_the_guessed_keyframes_flows_once():
    from dlrecon.flow.dis import DisFlow, FlowPool, to_gray
    from dlrecon.tracking.keyframes import KeyframeSelector
    from dlrecon.tracking.readahead import NEEDED, READ_AHEAD, ReadAhead

    class CountingPool(FlowPool):   # records the priority of every flow submitted
        def __init__(self):
            super().__init__(2)
            self.submitted = []

        def submit_flow(self, preset, a, b, priority=1):
            self.submitted.append(priority)
            return super().submit_flow(preset, a, b, priority)

    inputs = _inputs(8, shift_per_frame=3)
    cfg = TrackConfig(long_side=W, keyframe_flow=4.0)     # 3 px a frame: frame 1 is no keyframe, frame 2 is
    gray = [to_gray(inputs.rgb(i)) for i in range(8)]
    shares: dict[int, float] = {}
    pool = CountingPool()
    reads = ReadAhead(cfg, 8, lambda i: gray[i], [gray[0]],
                      KeyframeSelector(cfg.keyframe_flow, cfg.keyframe_max_gap, cfg.keyframe_min_confident),
                      shares.get, pool)
    try:
        reads.start(0, gray[0], 0)
        for t in range(1, 5):   # the read-ahead flows are those the main loop would make
            f, conf = reads.flow_from_keyframe(t, gray[0])
            f_now, conf_now = reads.frame_flow(gray[0], t)
            np.testing.assert_array_equal(f, f_now)
            np.testing.assert_array_equal(conf, conf_now)
        assert pool.submitted == []            # keyframe 0 has no P_k yet: no guess
        shares[0] = 1.0
        reads.probability_ready(0)             # guesses: frame 2 comes next, its flows start
        started = len(pool.submitted)
        assert started > 0 and set(pool.submitted) == {READ_AHEAD}
        job = reads.keyframe_flows(0, 2, gray[2], [(1, gray[1])])
        assert len(pool.submitted) == started and [t for t, _, _ in job.pending] == [1]
        np.testing.assert_array_equal(job.bwd.result(), DisFlow(cfg.edge_flow_preset)(gray[2], gray[0]))
        other = reads.keyframe_flows(0, 3, gray[3], [(1, gray[1]), (2, gray[2])])   # not the guess: started now
        assert len(pool.submitted) > started and set(pool.submitted[started:]) == {NEEDED}
        assert [t for t, _, _ in other.pending] == [1, 2]
    finally:
        pool.close()


def test_fill_preset_links_each_non_keyframe_again_by_flows_both_ways_with_their_forward_backward_confidence():
    inputs = _inputs(16)
    tr = Tracker(TrackConfig(long_side=W, keyframe_max_gap=5, global_iters=0), inputs)   # fill_preset fine
    res = tr.run()
    assert np.isfinite(res.cam_to_world).all()
    kf = res.keyframes
    frames = [t for t in range(inputs.count) if t not in kf]
    fresh = dict(tr._fill_links(frames))
    assert list(fresh) == frames
    for t in frames:
        assert [a for a, _, _ in fresh[t]] == [a for a, _, _ in tr.links[t]]   # the same keyframes as before
        for a, target, conf in fresh[t]:
            inner = (conf > 0.5) & (tr.grid.coords[:, 0] > 20) & (tr.grid.coords[:, 0] < W - 20)
            assert inner.mean() > 0.5, (t, a)
            # the texture slides 3 px a frame to the left: keyframe a's pixels sit 3 (t - f_a) px further left in t
            shift = np.median(target[inner, 0] - tr.grid.coords[inner, 0])
            assert shift == pytest.approx(-3.0 * (t - kf[a]), abs=0.25), (t, a, shift)
    assert list(Tracker(TrackConfig(long_side=W, fill_preset=""), inputs)._fill_links(frames)) == []   # off: the pass's links
