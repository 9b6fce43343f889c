"""Evaluation of retrieval policies, by concern: :mod:`.config` (settings, pile seeds),
:mod:`.checkpoints` (module lookup), :mod:`.episodes` (one episode), :mod:`.stats`
(Wilson intervals, summaries), :mod:`.run` (the paired loop) and :mod:`.report`
(results.json / results.md). ``python -m affordance.evaluate`` is the command line."""
