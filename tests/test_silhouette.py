"""Background subtraction (shadows, noise, morphology) and signed distance fields."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from mvtrack.errors import InputError
from mvtrack.silhouette import (Background, SilhouetteOptions, background_from_frames, clean_mask,
                                colour_distortion, foreground_mask, foreground_masks, iou, raw_foreground,
                                euclidean_distance, sample_indices, signed_distance)

H, W = 240, 320


def textured_background(rng, noise=0.0):
    yy, xx = np.mgrid[0:H, 0:W]
    base = 120 + 40 * np.sin(xx / 15.0) * np.cos(yy / 11.0)
    bg = np.stack([base, base + 10 * np.sin(yy / 7.0), base - 10 * np.cos(xx / 9.0)], 2)
    return np.clip(bg + rng.normal(0, noise, bg.shape), 0, 255)


def person_mask():
    """A body-like silhouette: trunk, head, two legs and one thin (3 px) arm."""
    m = np.zeros((H, W), np.uint8)
    cv2.ellipse(m, (160, 110), (22, 45), 0, 0, 360, 1, -1)
    cv2.circle(m, (160, 52), 13, 1, -1)
    cv2.rectangle(m, (146, 150), (156, 215), 1, -1)
    cv2.rectangle(m, (164, 150), (174, 215), 1, -1)
    cv2.rectangle(m, (188, 80), (190, 140), 1, -1)      # a thin arm, 3 px wide, apart from the trunk
    return m.astype(bool)


def frame_with(bg, mask, colour, rng, noise):
    img = bg.copy()
    img[mask] = colour
    return np.clip(img + rng.normal(0, noise, img.shape), 0, 255).astype(np.uint8)


def test_sample_indices_spread_over_the_video():
    assert sample_indices(0) == []
    assert sample_indices(5, 25) == [0, 1, 2, 3, 4]
    idx = sample_indices(1000, 25)
    assert len(idx) == 25 and idx[0] == 0 and idx[-1] == 999


def test_temporal_median_removes_a_moving_subject(rng):
    bg = textured_background(rng)
    frames = []
    for k in range(9):
        m = np.zeros((H, W), bool)
        m[100:150, 20 + 30 * k: 45 + 30 * k] = True      # the subject walks across
        frames.append(frame_with(bg, m, (20, 200, 30), rng, 2.0))
    model = background_from_frames(frames)
    assert np.abs(model.mean - bg).max() < 12.0
    assert model.sigma is not None and np.median(model.sigma) < 4.0
    # one frame: no per-pixel noise
    assert background_from_frames(frames[:1]).sigma is None


def test_background_median_kernel_equals_numpy(rng):
    """The per-pixel median and MAD of the samples are numpy's bit for bit: odd and even counts,
    ties (a static background repeats its values), the fewest frames with a noise estimate."""
    from mvtrack.silhouette import MAD_TO_SIGMA

    for n in (3, 4, 15, 16):
        frames = [rng.integers(0, 256, (13, 17, 3)).astype(np.uint8) for _ in range(n)]
        frames[1][:5] = frames[0][:5]                                # ties
        stack = np.stack([f.astype(np.float32) for f in frames])
        med = np.median(stack, axis=0)
        mad = np.median(np.abs(stack - med[None]), axis=0).max(axis=2)
        model = background_from_frames(frames)
        np.testing.assert_array_equal(model.mean, med)
        np.testing.assert_array_equal(model.sigma, (MAD_TO_SIGMA * mad).astype(np.float32))
        assert model.mean.dtype == np.float32 and model.sigma.dtype == np.float32


def test_background_errors():
    with pytest.raises(InputError, match="no frames"):
        background_from_frames([])
    with pytest.raises(InputError, match="different sizes"):
        background_from_frames([np.zeros((4, 4, 3), np.uint8), np.zeros((5, 4, 3), np.uint8)])
    with pytest.raises(InputError, match="the frame 4x4"):
        foreground_mask(np.zeros((4, 4, 3), np.uint8), Background(np.zeros((5, 5, 3), np.float32)))


@pytest.mark.parametrize("colour", [(40, 60, 200), (200, 180, 40), (30, 30, 30), (230, 230, 230)])
def test_foreground_of_a_noisy_frame(rng, colour):
    bg = textured_background(rng, 0.0)
    truth = person_mask()
    frame = frame_with(bg, truth, colour, rng, 4.0)
    bg_frame = np.clip(bg + rng.normal(0, 4.0, bg.shape), 0, 255).astype(np.uint8)
    m = foreground_mask(frame, Background(bg_frame.astype(np.float32)))
    assert iou(m, truth) > 0.97
    assert m[80:141, 188:191].mean() > 0.9              # the thin arm survives


def test_shadows_are_background_dark_objects_are_not(rng):
    bg = textured_background(rng, 0.0)
    truth = person_mask()
    img = bg.copy()
    shadow = np.zeros((H, W), bool)
    shadow[200:235, 100:260] = True                      # a cast shadow on the floor
    img[shadow] *= 0.7
    img[truth] = bg[truth] * 0.25                        # a dark (same-hue) subject
    frame = np.clip(img + rng.normal(0, 2.0, img.shape), 0, 255).astype(np.uint8)
    m = foreground_mask(frame, Background(bg.astype(np.float32)))
    assert m[shadow & ~truth].mean() < 0.02
    assert iou(m, truth) > 0.95
    # with shadows disabled the shadow is foreground
    m2 = foreground_mask(frame, Background(bg.astype(np.float32)), SilhouetteOptions(shadow_min_brightness=1.0))
    assert m2[shadow & ~truth].mean() > 0.9


def test_colour_distortion_splits_brightness_and_chroma():
    B = np.full((1, 2, 3), 100.0)
    I = np.array([[[50.0, 50.0, 50.0], [100.0, 100.0, 160.0]]])
    alpha, cd = colour_distortion(I, B)
    assert alpha[0, 0] == pytest.approx(0.5, abs=1e-3) and cd[0, 0] == pytest.approx(0.0, abs=0.1)
    assert cd[0, 1] > 40


def test_clean_mask_drops_speckles_and_fills_pinholes():
    truth = person_mask()
    m = truth.copy()
    m[10, 10] = m[30, 300] = True                        # speckles
    m[110, 160] = m[100, 155] = False                    # pinholes in the trunk
    out = clean_mask(m)
    assert not out[10, 10] and not out[30, 300]
    assert out[110, 160] and out[100, 155]
    # a real gap between arm and trunk stays open
    assert not out[110, 185]


def test_raw_foreground_needs_a_difference(rng):
    bg = textured_background(rng, 0.0).astype(np.float32)
    assert not raw_foreground(bg.astype(np.uint8), Background(bg)).any()


def test_foreground_masks_checks_counts(rng):
    bg = textured_background(rng).astype(np.float32)
    with pytest.raises(InputError, match="2 views but 1 backgrounds"):
        foreground_masks([bg, bg], [Background(bg)])


def test_signed_distance_of_a_disc():
    yy, xx = np.mgrid[0:101, 0:101]
    r = np.hypot(xx - 50, yy - 50)
    disc = r <= 20.0
    d = signed_distance(disc)
    # pixels next to the boundary read -1/2 inside and +1/2 outside
    inside_edge = disc & (cv2.erode(disc.astype(np.uint8), np.ones((3, 3), np.uint8)) == 0)
    assert np.allclose(d[inside_edge], -0.5, atol=0.45)
    assert d[50, 50] == pytest.approx(-20.0, abs=0.6)
    far = r > 25
    np.testing.assert_allclose(d[far], r[far] - 20.0, atol=0.75)
    assert (d[disc] < 0).all() and (d[~disc] > 0).all()


@pytest.mark.parametrize("shape", [(60, 80), (100, 100), (240, 320)])
def test_distance_fields_are_exact_and_the_same_on_every_call(shape):
    # OpenCV's IPP true distance transform reads uninitialised scratch memory (opencv/opencv#24082):
    # on these shapes its results changed in the last bits from one call to the next (2 distinct
    # results in 30 calls), which made tracking runs irreproducible
    from scipy import ndimage

    H_, W_ = shape
    yy, xx = np.mgrid[:H_, :W_]
    mask = ((yy - H_ / 2) ** 2 / (H_ / 3) ** 2 + (xx - W_ / 2) ** 2 / (W_ / 10) ** 2 < 1) | \
        ((yy > H_ // 5) & (yy < H_ // 3) & (xx > W_ // 2) & (xx < 3 * W_ // 4))
    sdfs = {signed_distance(mask).tobytes() for _ in range(30)}
    assert len(sdfs) == 1
    d = euclidean_distance((~mask).astype(np.uint8))
    assert d.dtype == np.float32 and d.shape == shape
    np.testing.assert_allclose(d, ndimage.distance_transform_edt(~mask), rtol=1e-6, atol=0)
    sdf = np.frombuffer(sdfs.pop(), np.float32).reshape(shape)
    exact = np.where(mask, 0.5 - ndimage.distance_transform_edt(mask), ndimage.distance_transform_edt(~mask) - 0.5)
    np.testing.assert_allclose(sdf, exact, rtol=1e-6, atol=1e-6)


def test_distance_transform_leaves_the_callers_ipp_setting():
    before = cv2.ipp.useIPP()
    try:
        for flag in (True, False):
            cv2.ipp.setUseIPP(flag)
            set_ = cv2.ipp.useIPP()   # (stays False in a build without IPP)
            euclidean_distance(np.ones((8, 8), np.uint8))
            assert cv2.ipp.useIPP() == set_
    finally:
        cv2.ipp.setUseIPP(before)


def test_signed_distance_empty_and_full():
    assert (signed_distance(np.zeros((4, 5), bool)) > 0).all()
    assert (signed_distance(np.ones((4, 5), bool)) < 0).all()


def test_iou():
    a = np.zeros((4, 4), bool)
    b = a.copy()
    assert iou(a, b) == 1.0
    a[:2] = True
    b[1:3] = True
    assert iou(a, b) == pytest.approx(4 / 12)


@pytest.mark.parametrize("gains", [(1.25, 1.25, 1.25), (0.8, 0.8, 0.8), (1.1, 1.0, 0.9)])
def test_a_global_colour_change_is_not_foreground(rng, gains):
    """A camera's automatic exposure (equal gains) or white balance (unequal ones) changes the whole
    frame: the subject alone is foreground, as in the unchanged frame (without the gains a
    brightened or recoloured background is foreground nearly everywhere)."""
    from mvtrack.silhouette import global_gain

    bg = textured_background(rng, 0.0)
    truth = person_mask()
    frame = frame_with(bg, truth, (40, 200, 90), rng, 2.0)
    model = Background(bg.astype(np.float32), np.full((H, W), 2.0, np.float32))   # a clip's: noise 2
    changed = np.clip(frame.astype(np.float32) * np.float32(gains), 0, 255).astype(np.uint8)
    np.testing.assert_allclose(global_gain(changed, model.mean), gains, rtol=0.01)
    assert global_gain(frame, model.mean) is None                    # within the tolerance: none
    m = foreground_mask(changed, model)
    assert iou(m, truth) > 0.95
    if max(gains) > 1:   # (an equal darkening alone is a shadow to the colour model, gain or not)
        off = foreground_mask(changed, model, SilhouetteOptions(gain_tolerance=np.inf))
        assert off[~truth].mean() > 0.5


def test_global_gain_is_the_background_s_not_the_subject_s(rng):
    """A bright subject covering a third of the view does not move the estimate."""
    from mvtrack.silhouette import global_gain

    bg = textured_background(rng, 0.0)
    big = np.zeros((H, W), bool)
    big[:, : W // 3] = True
    frame = frame_with(bg, big, (250, 250, 250), rng, 2.0)
    assert global_gain(frame, bg) is None
    np.testing.assert_allclose(global_gain(np.clip(frame * 1.1, 0, 255), bg), 1.1, rtol=0.01)


def test_a_small_blob_next_to_the_subject_is_kept_a_far_one_is_not():
    """320x240: a body of 720 px, a 48-px foot one row below it (under the 61-px minimum blob) and
    an equal blob far away: the foot stays, the far blob and a 6-px speck next to the body go; the
    tracker's clean-up in the subject's box gives the same mask."""
    from mvtrack.foreground import clean_roi

    raw = np.zeros((240, 320), np.uint8)
    raw[85:161, 150:160] = 1          # body: 76 x 10 = 760 px (minus nothing)
    raw[162:168, 153:161] = 1         # foot: 6 x 8 = 48 px, one empty row below the body
    raw[20:26, 20:28] = 1             # the same blob far off
    raw[120:122, 163:166] = 1         # a 6-px speck 3 px beside the body
    opts = SilhouetteOptions()
    assert 48 < opts.min_blob_frac * 240 * 320
    m = clean_mask(raw, opts)
    assert m[162:168, 153:161].all(), "the foot"
    assert not m[20:26, 20:28].any(), "the far blob"
    assert not m[120:122, 163:166].any(), "the speck (under the relative minimum)"
    np.testing.assert_array_equal(clean_roi(raw, opts)[0], m)


def test_mad_to_sigma_is_the_normal_consistency_factor(rng):
    """One factor for every robust scale (mvtrack.robuststats): 1 / Phi^-1(3/4), and the MAD of normal
    samples times it estimates their standard deviation."""
    from scipy.stats import norm

    from mvtrack import anchors, partcolours, silhouette, tracker
    from mvtrack.robuststats import MAD_TO_SIGMA

    assert MAD_TO_SIGMA == pytest.approx(1.0 / norm.ppf(0.75), abs=5e-5)
    x = rng.normal(3.0, 2.5, 200_000)
    assert MAD_TO_SIGMA * np.median(np.abs(x - np.median(x))) == pytest.approx(2.5, rel=0.01)
    assert anchors.MAD_TO_SIGMA is partcolours.MAD_TO_SIGMA is silhouette.MAD_TO_SIGMA is tracker.MAD_TO_SIGMA
