"""Datasets: collecting expert rollouts (`collect`), writing them as Minari datasets (`build`, `ids`) and reading
them back as the slices BC trains on (`loading`)."""
