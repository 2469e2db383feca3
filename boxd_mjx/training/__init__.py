"""From a `TrainConfig` to a finished run directory: the training core, standing on `boxd_mjx.agents`.

`config` (the settings) -> `build` (checked, settled, made into parts) -> `program` (the compiled
chunk, of `step`s over `state`) -> `trainer` (the host loop). Beside them: the replay `buffer`,
`sharding` (seeds over devices), `pacing` (chunks and pieces), `scoring` (the evaluation protocol and
IQM), and the run directory's files: `metrics`, `tensorboard`, `checkpoint`, `policy`, `rundir`.
"""
