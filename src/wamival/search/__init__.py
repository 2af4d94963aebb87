"""Schedule search: the fewest attacked frames that break a track, and the schedule that does it.

The paper samples a fixed grid of Test(s, k) (k consecutive frames from step s, one strategy); the worst
case is a schedule: any frames (not necessarily consecutive), any window in each, any goal. This
package searches schedules of at most K frames for one target over the campaign's replay cache, so a
candidate schedule costs a tracker replay, never a detector pass.

- :mod:`~wamival.search.schedule`: actions ``(step, strategy)``, the evaluation of a schedule (the
  replay, the verdict distance), the per-(frame, window, goal) perturbation cache;
- :mod:`~wamival.search.methods`: greedy, beam and exhaustive search (the exact reference on short
  horizons), and what they found (:class:`~wamival.search.methods.SearchResult`);
- :mod:`~wamival.search.target`: one target's search end to end (neighbour for ``hijack``, checks,
  ``search.json`` and its plot);
- :mod:`~wamival.search.commands`: ``wamival search``; :mod:`~wamival.search.campaign`: campaigns with
  ``mode = "search"`` and their comparison with the grid.

Example: how many schedules the exhaustive search enumerates (n attackable steps, K frames, S
strategies), and schedules of actions applied in step order:

>>> from wamival.search.schedule import Action
>>> from wamival.search.methods import schedule_count
>>> schedule_count(steps=19, max_frames=4, strategies=1)  # the paper's steps 5..23, K = 4, miss only
5035
>>> sorted([Action(9, "miss"), Action(5, "hijack")])
[Action(step=5, strategy='hijack'), Action(step=9, strategy='miss')]
"""
