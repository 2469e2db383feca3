"""The commands a user runs, standing on `boxd_mjx.training`: `train` (the training command line),
`experiment` (every task x algorithm pair as a resumable run), `rescore` (policies played in the
reference suite), `render` (one episode as a video) and `plot` (the paper's figures).
"""
