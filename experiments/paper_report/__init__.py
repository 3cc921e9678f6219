"""The parts of experiments/report.py: the comparison's report from its per-seed logs.

  variants.py    the variants: order, labels, colours, which are set against which
  logs.py        the per-seed CSVs read into ModeData; what the record holds and lacks
  statistics.py  paired bootstrap differences, IQM, bands (pure numpy, explicit generators)
  summary.py     one mode's numbers (paper_summary.json): leads, sample efficiency, the prior's part
  tables.py      paper_tables.md and the number formats every text shares
  headline.py    the answer in one sentence, and headline.md
  figures.py     the figures and their captions (figures.md)

Definitions:

* Only the epochs that every seed of every variant of a mode logged (the common epoch range) enter
  any statistic of that mode; the "last window" is its last 5 epochs (all of them when fewer).
* Seeds are paired across variants (seed k of every variant saw the same evaluation routes at every
  epoch), so a difference between two variants is taken per seed: d_s = mean over the window's
  epochs of a minus that of b; reported are mean_s d_s, its percentile bootstrap 95% CI (seeds
  resampled with replacement) and how many seeds have d_s > 0. Over all common epochs this is the
  paired difference of the areas under the curves: a seed's AUC is taken as its mean evaluation
  return over the common epochs (the area under its per-epoch curve, one unit per epoch, divided by
  the number of epochs), so "AUC" and "mean over all epochs" are one number.
* IPK-MBPO is *ahead* of X at an epoch when that epoch's paired 95% CI lies above 0; its lead
  *ends* at the first epoch from which it is ahead at no later epoch (none when it is ahead at the
  last epoch; "never ahead" when it is ahead at none); X is ahead *from* epoch F when the CI lies
  below 0 at F and every later epoch.
* Sample efficiency: a level L is the basic controller's (or the executed prior's) mean evaluation
  return over all common epochs (mean over seeds of each seed's mean); a variant *reaches* L at the
  first epoch from which its mean over seeds is >= L at every later epoch ("never" when below L at
  the last epoch); per seed likewise on the seed's own curve.
* IQM (interquartile mean, as in rliable) of the pooled evaluation episodes of all seeds over the
  window, with fractional weighting (see `statistics.iqm`), and a bootstrap 95% CI over seeds (a
  resample of seeds pools its seeds' episodes).
* Curves: the mean over seeds per epoch with a percentile bootstrap 95% band (seeds resampled).

No part imports jax or ipk_jax: numpy and matplotlib only.
"""
