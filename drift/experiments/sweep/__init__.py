"""Optuna sweeps over ``sweeps/*.yaml`` search spaces (drift-sweep).

A study is created once (:func:`create_study`: the space, profile, seed and overrides are stored
as the study's user attributes), then any number of workers join it (:func:`run_worker`) until
the study holds N finished trials. The objective is the mean per-scene score on the **val**
split, never test; :func:`best_on_test` re-scores the best trial on test for the report.

Space file (YAML)::

    name: alpha_mix
    kind: inference        # inference: one base model, overrides at predict time
                           # training: every trial trains (shared runs keyed by config hash)
    metric: pdms           # pdms or epdms, maximized on val
    base: []               # training overrides of the base model / of every trial
    params:                # float / int (low, high, log, step) or categorical (choices)
      alpha_low: {type: float, low: 0.3, high: 0.7}
      count_low: {type: categorical, choices: [8, 16, 24, 32, 40]}
    derived:               # arithmetic on params and numbers only (+ - * / //), no code
      count_high: "48 - count_low"
    overrides:             # config overrides; ${name} is a param or a derived value
      - "model.inference.counts=[${count_low},${count_high}]"
    enqueue:               # optional: trials run first (e.g. the paper's default)
      - {alpha_low: 0.5, count_low: 32}
    pruning: {p_threshold: 0.1, n_startup_steps: 50, chunk: 100}   # inference kind only

Storage: a journal file (``journal:PATH`` or a plain path; one host) or an RDB URL
(``postgresql://…`` for many hosts, ``sqlite:///…``; with Optuna's heartbeat). A killed worker's
trial does not stay RUNNING: on RDB the heartbeat fails it; on a journal each trial holds a file
lock beside the journal (the OS drops it when the process dies), and the next worker to ask for a
trial marks a RUNNING trial whose lock is free as FAIL. Either way Optuna's
``RetryHeartbeatStaleTrialCallback`` re-queues its parameters.

Modules: ``space`` (the YAML file, parsed), ``corners`` (its overrides checked at every corner),
``study`` (storage, sampler, pruner, create / load), ``gate`` (which trial a worker runs next,
dead workers' trials reaped), ``worker`` (the trial loop and the best trial on test).
"""
