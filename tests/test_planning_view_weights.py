"""The planner's view-dependent weights: a candidate's information from the learned observation model by view."""

from __future__ import annotations

import numpy as np

from core.observation_model import ObservationModel, view_of
from tests.test_observation_model import hand_model


def test_view_weighted_candidate_blocks_are_the_unweighted_ones_scaled():
    from dataclasses import replace

    from service.planning import uncertainty as unc
    from tests.support.planning import random_state

    window, cameras = random_state(1, k=2, m=2, num_candidates=6)
    model = hand_model()
    plain = unc.UncertaintySettings()
    weighted = replace(plain, view_model=model)
    u0, vis0 = unc.candidate_projection_blocks(window, cameras, plain)
    u1, vis1 = unc.candidate_projection_blocks(window, cameras, weighted)
    w = unc.view_weights(window, cameras, weighted)
    future = window.poses_m[window.num_past:]
    d, e, y = model.cells(*view_of(cameras.position_m, np.broadcast_to(future, cameras.batch_shape + future.shape[-2:])))
    expected = (1.0 - model.miss[d, e, y]) / model.std_2d_px[d, e, y] ** 2 / model.nominal_information
    np.testing.assert_allclose(w, expected)
    assert w.std() > 0  # the candidates see the subject from different cells
    np.testing.assert_array_equal(vis0, vis1)
    np.testing.assert_allclose(u1, u0 * w[..., None, None], rtol=1e-12, atol=0)
    fast = unc.score_candidates(window, cameras, weighted)
    ref = unc.score_candidates_reference(window, cameras, weighted)
    np.testing.assert_allclose(fast.scores, ref.scores, rtol=1e-6)
    assert not np.allclose(fast.scores, unc.score_candidates(window, cameras, plain).scores)


def test_planning_view_weights_loads_the_model_into_the_uncertainty():
    import config
    from service.daemon.runner import pipeline_settings
    from service.daemon.settings import DaemonSettings

    cfg = config.load()
    assert pipeline_settings(cfg, DaemonSettings.from_config(cfg)).uncertainty.view_model is None
    on = config.load(overrides={"planning.view_weights": True})
    assert isinstance(pipeline_settings(on, DaemonSettings.from_config(on)).uncertainty.view_model, ObservationModel)
