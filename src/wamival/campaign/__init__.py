"""Campaigns: the plumbing that runs the science of :mod:`wamival.validate` at scale.

- :mod:`~wamival.campaign.campaign_config`: the campaign file (a grid over ``validate`` values);
- :mod:`~wamival.campaign.campaign`: check a campaign, build the replay cache, run every Test(s, k);
- :mod:`~wamival.campaign.runner`: the resumable loop writing each run into the store;
- :mod:`~wamival.campaign.store`: the results store (one SQLite file, one row per run);
- :mod:`~wamival.campaign.executors`: where runs execute (the one-verb :class:`Executor` role: local
  processes or Ray);
- :mod:`~wamival.campaign.commands`: ``wamival campaign``.
"""
