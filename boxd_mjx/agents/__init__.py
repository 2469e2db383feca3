"""The learners: pure functions of (state, batch, key) on one contract (`types.Learner`).

Base learners (`td3`, `sac`, `redq`), BOXD's combinator over any of them (`boxd`) and its acting
schedule (`schedule`), the paper's comparison algorithms (`oac`, `derl` with `rnd`, `bro` with
`bandit`), the networks they share (`networks`), and the registry that builds each by name with
its defaults (`registry`). Nothing here knows about environments, buffers or the trainer.
"""
