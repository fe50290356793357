"""The ETH/UCY sampling: AR(1) rollout noise, the card field, the validation-only choice and its page."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

from dynoslam_predictor import ethucy_sampling
from dynoslam_predictor.ethucy import FOLDS, GOALS, weights_dir
from dynoslam_predictor.models import SAMPLING_FIELD, Sampling, load_predictor
from dynoslam_predictor.network import noise_with_silent_first


def test_uncorrelated_noise_is_the_draws_as_before_and_the_first_copy_is_silent() -> None:
    noise = noise_with_silent_first(5, 2, 3, 4, torch.Generator().manual_seed(3))
    expected = torch.randn((5, 2, 3, 4, 2), generator=torch.Generator().manual_seed(3))
    expected[:, :, 0] = 0.0
    assert torch.equal(noise, expected.flatten(1, 2))


def test_correlated_noise_is_ar1_with_unit_variance_and_one_held_draw_at_correlation_one() -> None:
    held = noise_with_silent_first(6, 1, 3, 2, torch.Generator().manual_seed(1), correlation=1.0)
    assert torch.equal(held, held[:1].expand_as(held)) and torch.all(held[:, 0] == 0.0)
    draws = noise_with_silent_first(4, 1, 20001, 5, torch.Generator().manual_seed(2), correlation=0.8)[:, 1:]
    flat = draws.reshape(4, -1)
    assert torch.allclose(flat.var(dim=1), torch.ones(4), atol=0.02)
    for step in range(3):
        lag = torch.corrcoef(flat[step : step + 2])[0, 1]
        assert lag == pytest.approx(0.8, abs=0.01)
    with pytest.raises(ValueError, match='correlation'):
        noise_with_silent_first(2, 1, 2, 1, torch.Generator(), correlation=1.5)


def test_a_card_without_sampling_draws_as_trained_and_bad_sampling_is_refused() -> None:
    assert Sampling.from_card({}) == Sampling(0.0, 1.0)
    stored = Sampling(0.9, 0.4, {'command': 'x'})
    assert Sampling.from_card({SAMPLING_FIELD: stored.to_dict()}) == stored
    for correlation, factor in ((-0.1, 1.0), (1.1, 1.0), (0.5, 0.0)):
        with pytest.raises(ValueError, match='sampling'):
            Sampling(correlation, factor)


TABLE = {  # (correlation, factor) -> best-of-N ADE, FDE and NLL of the stand-in: (1, 0.5) has the smallest sum
    # but a worse NLL than the trained (0, 1); of the others (0.5, 1) has the smallest sum (not the smallest ADE)
    (0.0, 0.5): (0.32, 0.70, 0.9), (0.0, 1.0): (0.30, 0.50, 1.0), (0.5, 0.5): (0.20, 0.60, 1.0),
    (0.5, 1.0): (0.28, 0.49, 0.8), (1.0, 0.5): (0.25, 0.40, 2.0), (1.0, 1.0): (0.31, 0.66, 1.1),
}


def _copy_fold_cards(root: Path) -> None:
    for fold in FOLDS:
        target = weights_dir(fold, root)
        target.mkdir(parents=True)
        for name in ('gat.json', 'gat.pt'):
            shutil.copy(weights_dir(fold) / name, target / name)


def test_the_choice_is_the_smallest_validation_objective_the_test_scenes_unread_and_saved_to_each_card(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """A stand-in scorer whose scores depend on the predictor's sampling: of the grid points whose NLL is no worse
    than the trained sampling's, the one with the smallest ADE + FDE is chosen, only val/ files are read, and
    each card gets the choice applied to its own trained noise scale when loaded."""
    _copy_fold_cards(tmp_path)
    read: list[str] = []
    monkeypatch.setattr(ethucy_sampling, 'load_files', lambda names, data_dir=None: read.extend(names) or [])
    trained = {fold: ethucy_sampling.trained_noise_scale('gat_stochastic', fold, tmp_path) for fold in FOLDS}

    def score(scenes, predictor, samples, seed):
        factor = round(predictor.noise_scale / trained[fold_of[id(predictor)]], 6)
        ade, fde, nll = TABLE[(predictor.noise_correlation, factor)]
        return SimpleNamespace(best_ade=ade, best_fde=fde, calibration=SimpleNamespace(nll=nll))

    fold_of: dict[int, str] = {}
    real_load = ethucy_sampling.load_predictor

    def load(model, directory, dt):
        predictor = real_load(model, directory, dt=dt)
        fold_of[id(predictor)] = directory.name.removeprefix('ethucy_').upper()
        return predictor

    monkeypatch.setattr(ethucy_sampling, 'load_predictor', load)
    monkeypatch.setattr(ethucy_sampling, 'evaluate_scenes', score)
    tuning = ethucy_sampling.tune('gat_stochastic', tuple(FOLDS), None, 20, 0, (0.0, 0.5, 1.0), (0.5, 1.0),
                                  root=tmp_path)
    assert read and all(name.startswith('val/') for name in read)
    assert len(tuning.scores) == len(TABLE)
    assert min(tuning.scores, key=lambda score: score.objective).correlation == 1.0  # excluded by its NLL
    assert (tuning.chosen.correlation, tuning.chosen.scale_factor) == (0.5, 1.0)
    assert tuning.chosen.objective == pytest.approx(0.77) and tuning.trained.mean_nll == pytest.approx(1.0)
    before = json.loads((weights_dir('ETH', tmp_path) / 'gat.json').read_text())
    written = ethucy_sampling.save(tuning, {'command': 'test', 'commit': None, 'dirty': None}, tmp_path)
    assert len(written) == 5
    after = json.loads((weights_dir('ETH', tmp_path) / 'gat.json').read_text())
    assert {k: v for k, v in after.items() if k != SAMPLING_FIELD} == {
        k: v for k, v in before.items() if k != SAMPLING_FIELD}
    assert after[SAMPLING_FIELD]['provenance']['validation']['best_ade'] == pytest.approx(0.28)
    predictor = real_load('gat_stochastic', weights_dir('ETH', tmp_path), dt=0.4)
    assert predictor.noise_correlation == 0.5
    assert predictor.noise_scale == pytest.approx(trained['ETH'])


def test_the_page_computes_its_verdicts_from_the_held_out_means() -> None:
    from dynoslam_tools.commands.ethucy_sampling import _page

    scores = [ethucy_sampling.SamplingScore(c, f, {'ETH': (0.2 + c / 10, 0.4)}, {'ETH': 1.0})
              for c in (0.0, 1.0) for f in (1.0,)]
    tuning = ethucy_sampling.SamplingTuning('gat_stochastic', 20, 0, scores)
    test = {'trained': ethucy_sampling.SamplingScore(0.0, 1.0, {'ETH': (0.32, 0.54)}, {'ETH': 1.2}),
            'chosen': ethucy_sampling.SamplingScore(0.0, 1.0, {'ETH': (0.31, 0.50)}, {'ETH': 1.3})}
    met = {'best_ade': test['chosen'].best_ade <= GOALS.best_ade, 'best_fde': test['chosen'].best_fde <= GOALS.best_fde}
    page = _page(tuning, test, met, GOALS)
    assert '**0.200 / 0.400 (1.00)**' in page  # the chosen grid point: correlation 0
    assert '| 0.310 / 0.500 | 1.30 |' in page
    assert 'best-of-20 ADE ≤ 0.3 m: 0.310 → **not met**' in page
    assert 'best-of-20 FDE ≤ 0.55 m: 0.500 → **met**' in page


def test_the_shipped_fold_cards_carry_the_sampling_their_page_chose() -> None:
    """Each fold's stochastic GAT loads with its card's sampling (the page docs/results/ethucy_sampling.md)."""
    for fold in FOLDS:
        card = json.loads((weights_dir(fold) / 'gat.json').read_text())
        sampling = Sampling.from_card(card)
        predictor = load_predictor('gat_stochastic', weights_dir(fold), dt=0.4)
        assert predictor.noise_correlation == sampling.correlation
        assert predictor.noise_scale == pytest.approx(card['noise_scale'] * sampling.scale_factor)
        assert sampling.provenance is not None and 'ethucy-sampling' in sampling.provenance['command']


def test_a_grid_without_the_trained_sampling_is_refused() -> None:
    with pytest.raises(ValueError, match='trained sampling'):
        ethucy_sampling.tune('gat_stochastic', ('ETH',), None, 20, 0, (0.5, 1.0), (0.5, 1.0))
    with pytest.raises(ValueError, match='does not sample'):
        ethucy_sampling.tune('gat', ('ETH',))
