"""A generic closed-loop evaluation harness: any generator, any tracker, any robot.

A rollout is one independent task: a prompt schedule, a generator (an import
string with keyword arguments), a seed, gated by the :class:`~flowguard.Gate` or
not. It is generated as a streamed reference, tracked in closed loop by a
:class:`~flowguard.eval.tracker.Tracker`, scored over the robot's joints
(:mod:`flowguard.evaluation`) and written to a content-addressed Parquet store, one
file per task, so an interrupted run resumes and rollouts shared by two
experiments run once.

Modules, one concern each:

* :mod:`~flowguard.eval.components`: ``"module:callable"`` plus kwargs, built lazily.
* :mod:`~flowguard.eval.tracker`: the ``Tracker`` protocol (``reset`` / ``step`` / ``result``).
* :mod:`~flowguard.eval.plan`: arms as data (named generator configs, gated or not) and
  the experiments that use them, from a TOML file or one ``--generator``.
* :mod:`~flowguard.eval.tasks`: the rollout tasks of each experiment.
* :mod:`~flowguard.eval.context`: what a worker needs, and its fingerprint.
* :mod:`~flowguard.eval.store`: the atomic content-addressed rollout store.
* :mod:`~flowguard.eval.rollout`: one rollout, generate -> track -> score.
* :mod:`~flowguard.eval.runner`: fan-out (serial, process pool, Ray) and resume.
* :mod:`~flowguard.eval.analysis`: tables with Wilson and bootstrap intervals.
* :mod:`~flowguard.eval.latency`: per-step latency of each arm's generator and the stages.

``flowguard evaluate`` (:mod:`flowguard.commands.evaluate`) drives it; ``flowguard
evaluate stage2`` is how a user fits ``tau_stab`` for their own model (see
``docs/evaluation.md``). ``flowguard`` never imports ``examples``: everything is
reached through import strings.
"""
