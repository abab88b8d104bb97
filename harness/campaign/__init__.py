"""Campaigns: grids of whole runs (cells) over seeds and configuration values, on Dask.

``harness campaign [--config FILE] [--out DIR] [--workers N | --scheduler ADDRESS]`` (``harness.cli``)

A campaign file is TOML::

    [campaign]
    seeds = 20                       # a count (derived from base.seed, below) or a list of seeds
    stages = ["plant", "impulse", "identify", "control"]
    recordings = false               # false: closed_loop.rerun = "none" in every cell (the default)
    [campaign.grid]                  # dotted run-config keys -> lists (cartesian product)
    "impulse.noise_rms_fraction" = [0.01, 0.02, 0.05, 0.10]

    [[campaign.group]]               # optional further grids; each may set name, seeds, stages, grid
    name = "closed_loop"
    seeds = 3
    stages = ["plant", "impulse", "identify", "control", "closed_loop"]

    [[campaign.geometry]]            # optional: a list of named run-config overrides
    name = "ss9-h1-x"                # each crossed with the seeds and every group's grid
    truss.pattern = "x-braced"
    truss.fixed_nodes = ["b0", "b9"]

    [base]                           # any `harness run --config` keys (dotted or as tables)
    control.n_rho = 21

The top-level ``[campaign]`` grid is the group ``main``; every ``[[campaign.group]]`` takes the
top-level ``seeds`` and ``stages`` unless it sets its own, and an empty grid unless it sets one.
``[[campaign.geometry]]`` entries (``name``, optional ``description``, run-config keys applied over
``[base]`` and under the grid values) are crossed with every group's grid and seeds; a group's
``geometries = [...]`` takes a subset. A cell's values then start with ``geometry = <name>``.
A cell is (grid values, seed index); cells of different groups with the same configuration and
seed are one cell, run with the longer stage list (so the closed-loop group above extends the
first three seeds of ``main`` instead of repeating their chain).

Seeds: ``seeds = N`` gives seed index k (0 <= k < N) the seed
``SeedSequence(base.seed).spawn(N)[k].generate_state(2, uint32)`` read as one 64-bit word and
shifted right by one (so it fits the harness's 63-bit range). Seed index k has the same seed
in every group and at every grid value, so statistics can be paired across seeds. A list of
seeds is used as given. Every cell records its seed (``campaign.json``, ``cells.csv``, its
manifest).

Each cell is exactly ``harness run`` of its configuration: ``harness.run.run_experiment`` into
``DIR/cells/<cell-id>/`` with ``workers = 1`` (the cells are the parallelism), its log in
``DIR/logs/<cell-id>.log``. ``DIR/campaign.json`` holds the campaign and every cell's status;
running the same command again skips cells whose manifest is ``complete`` with the same
``config.toml`` and reruns the others. A cell that raises is recorded ``failed`` with its
error; the cell of a killed worker is rescheduled by Dask (``ALLOWED_FAILURES``) and then
recorded failed. Ctrl-C (the first SIGINT/SIGTERM) cancels the outstanding cells, shuts the
embedded cluster down (its running cells then read ``interrupted`` and rerun next time) and
writes the summary of what is done.

Dask. By default an embedded ``distributed.LocalCluster(n_workers=N, threads_per_worker=1,
processes=True)`` (processes, not threads: MuJoCo's callbacks are process-global), started and
shut down by the command. ``--scheduler tcp://HOST:PORT`` submits to an existing cluster; start
one by hand with::

    dask scheduler --host 127.0.0.1 --port 8786 &
    dask worker tcp://127.0.0.1:8786 --nworkers 2 --nthreads 1 &

or on SLURM with dask-jobqueue (``SLURMCluster(cores=1, processes=1, ...)``, ``cluster.scale(n)``,
then pass ``cluster.scheduler_address``). Workers must import this package (``pip install -e .``
on a shared file system) and see ``DIR`` at the same path.

Aggregation: ``DIR/cells.csv`` (one row per cell; the columns are ``aggregate.cell_row``'s) and
``DIR/summary.md`` with figures in ``DIR/figures/`` (``harness.report.campaign``). The LQG effort
levels are defined at ``aggregate.lqg_at_effort``; the claims, their statistics, thresholds and
verdict rules at ``harness.stages.claims`` (one table, which each run's report evaluates too).

Modules: ``spec`` (campaign file -> cells), ``state`` (the campaign directory, ``campaign.json``),
``execute`` (a cell in a worker, the Dask cluster, resume and cancellation), ``aggregate``
(``cells.csv`` and the summary from each cell's typed results). The command is ``harness
campaign`` (``harness.cli``).
"""
