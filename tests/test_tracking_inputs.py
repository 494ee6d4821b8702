"""The run's dataset input under a race: two sweep workers of one experiment log the same dataset together.

MLflow's ``log_inputs`` checks whether the experiment already holds the dataset and inserts it when not; two
processes between check and insert make the second fail with ``UNIQUE constraint failed: datasets...`` (seen in
CI with two workers on one server). ``log_dataset`` retries that error (the row now exists, the retry only
links it) and lets every other error through.
"""
from __future__ import annotations

import pytest
from mlflow import MlflowClient
from mlflow.exceptions import MlflowException

from bevbench.config import resolve
from bevbench.data.synthetic import write_synthetic_dataset
from bevbench.training.tracking import log_dataset

UNIQUE = ("BAD_REQUEST: (sqlite3.IntegrityError) UNIQUE constraint failed: datasets.experiment_id, datasets.name, "
          "datasets.digest")


class RacingClient:
    """The real client, whose first ``log_inputs`` calls fail as the loser of the race does: the other process
    inserted the dataset row (done here for real, through a second run) just before this one's insert."""

    def __init__(self, client: MlflowClient, error: str, failures: int, other_run: str | None = None):
        self.client, self.error, self.failures, self.other_run, self.calls = client, error, failures, other_run, 0

    def log_inputs(self, run_id, datasets):
        self.calls += 1
        if self.calls <= self.failures:
            if self.other_run and self.calls == 1:
                self.client.log_inputs(self.other_run, datasets=datasets)  # the winner's insert
            raise MlflowException(self.error)
        return self.client.log_inputs(run_id, datasets=datasets)


@pytest.fixture
def store(tmp_path):
    client = MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
    exp = client.create_experiment("race")
    data = write_synthetic_dataset(tmp_path / "data", [("Town01", 0)], 2, bev=resolve("smoke").bev)
    return client, exp, data


def _inputs(client, run_id):
    return client.get_run(run_id).inputs.dataset_inputs


def test_loser_of_the_dataset_insert_race_retries_and_links_the_row(store):
    client, exp, data = store
    a, b = (client.create_run(exp).info.run_id for _ in range(2))
    racing = RacingClient(client, UNIQUE, failures=1, other_run=a)
    log_dataset(racing, b, data, {"train": 2}, {"train": "Town01:00"})
    assert racing.calls == 2
    for run in (a, b):
        (inp,) = _inputs(client, run)
        assert inp.dataset.name == "data"
    assert _inputs(client, a)[0].dataset.digest == _inputs(client, b)[0].dataset.digest


def test_other_errors_and_a_persistent_race_are_not_swallowed(store):
    client, exp, data = store
    run = client.create_run(exp).info.run_id
    with pytest.raises(MlflowException, match="RESOURCE_DOES_NOT_EXIST"):
        log_dataset(RacingClient(client, "RESOURCE_DOES_NOT_EXIST: no run", failures=1), run, data, {}, {})
    racing = RacingClient(client, UNIQUE, failures=99)
    with pytest.raises(MlflowException, match="UNIQUE"):
        log_dataset(racing, run, data, {}, {})
    assert racing.calls == 5 and _inputs(client, run) == []
