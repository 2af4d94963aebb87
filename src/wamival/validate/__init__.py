"""Reliability validation, the science: adversary, strategies, Test(s, k), distances, replay, analysis.

Running many Test(s, k) as a campaign (its file, store, runner and executors) is :mod:`wamival.campaign`.
"""
