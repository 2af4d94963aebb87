"""Campaigns: the plumbing that runs the science of :mod:`wamival.validate` at scale.

- :mod:`~wamival.campaign.campaign_config`: the campaign file (a grid over ``validate`` values);
- :mod:`~wamival.campaign.campaign`: check a campaign, build the replay cache, run every Test(s, k);
- :mod:`~wamival.campaign.runner`: the resumable loop writing each run into the store;
- :mod:`~wamival.campaign.store`: the results store (one SQLite file, one row per run);
- :mod:`~wamival.campaign.executors`: where runs execute (the one-verb :class:`Executor` role: local
  processes or Ray);
- :mod:`~wamival.campaign.commands`: ``wamival campaign``.

Example: a campaign's grid (2 targets x 2 starts s x 2 lengths k x 2 norms), every value checked as the
``validate`` section checks it, and a renamed key refused naming the new one:

>>> from wamival.campaign.campaign_config import CampaignConfig
>>> campaign = CampaignConfig.from_dict({"scene": "out/scene", "targets": [3, 8], "starts": [5, 9],
...                                      "lengths": [1, 2], "norms": ["linf", "l2"]})
>>> campaign.norms, campaign.attack_budgets
(('linf', 'l2'), (0.1,))
>>> len(campaign.run_keys([3, 8]))  # 2 targets x 2 starts x 2 lengths x 2 norms
16
>>> CampaignConfig.from_dict({"scene": "out/scene", "targets": 3, "epsilons": [0.1]})
Traceback (most recent call last):
...
ValueError: ...attack_budgets...
"""
