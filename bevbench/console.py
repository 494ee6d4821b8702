"""A quiet console for the long-running commands (``train``, ``sweep``, ``evaluate``, ``demo``).

What they print: our own progress and result lines, Lightning's progress bar, and real warnings. The known
library noise is silenced where it arises, each by the narrowest handle that reaches it, so that nothing else
(and no warning raised by bevbench's own code) is hidden:

* Lightning's INFO lines (the "Tip: ... litlogger / litmodels" advertisements, "GPU available: ...",
  "Loading `train_dataloader` ...", "`Trainer.fit` stopped: ...") go through the ``lightning.pytorch`` and
  ``lightning.fabric`` loggers at INFO: those loggers are raised to WARNING (their warnings still show).
* MLflow's INFO lines ("Creating initial MLflow database tables...") go through the ``mlflow`` and
  ``alembic`` loggers: raised to WARNING likewise.
* ``ModelCheckpoint``'s "Checkpoint directory ... exists and is not empty": a run folder holds ``run.json``
  and ``config.json`` before the first checkpoint by design (docs/training.md), so that one message from that
  one module is ignored.
* Deprecation warnings (``DeprecationWarning``, ``PendingDeprecationWarning``, ``FutureWarning``) attributed to
  third-party modules (e.g. torch's ``LeafSpec`` deprecation inside Lightning's ``_pytree``) are ignored; one
  attributed to a ``bevbench`` module (our code raising it, or calling a deprecated API) still shows.

``--verbose`` skips all of this. :func:`quiet_console` restores every logger level and warning filter on exit,
so calling the CLI in-process (the tests do) leaves the caller's logging as it was. Import-light: no torch.
"""
from __future__ import annotations

import argparse
import contextlib
import logging
import warnings
from typing import Iterator

#: Loggers whose INFO output is library chatter on our console.
NOISY_LOGGERS = ("lightning.pytorch", "lightning.fabric", "mlflow", "alembic")
#: Warning categories silenced when a third-party module raises them.
DEPRECATIONS = (DeprecationWarning, PendingDeprecationWarning, FutureWarning)
#: ModelCheckpoint's warning about the run folder (ours by design: run.json and config.json come first).
CHECKPOINT_DIR_WARNING = r"Checkpoint directory .* exists and is not empty"


def add_verbose_argument(parser: argparse.ArgumentParser) -> None:
    """``-v/--verbose``: show the library output :func:`quiet_console` silences."""
    parser.add_argument("-v", "--verbose", action="store_true",
                        help="show everything the libraries print (Lightning's tips and INFO lines, MLflow's INFO, deprecations)")


@contextlib.contextmanager
def quiet_console(verbose: bool = False) -> Iterator[None]:
    """Within the block, silence the known library noise (module docstring); ``verbose=True``: do nothing."""
    if verbose:
        yield
        return
    # Lightning's and MLflow's package imports set their loggers' levels (to INFO): import them first, then override
    import lightning.pytorch  # noqa: F401
    import mlflow  # noqa: F401

    levels = {name: logging.getLogger(name).level for name in NOISY_LOGGERS}
    with warnings.catch_warnings():
        for category in DEPRECATIONS:
            warnings.filterwarnings("ignore", category=category)
            warnings.filterwarnings("default", category=category, module=r"bevbench(\.|$)")  # checked first
        warnings.filterwarnings("ignore", message=CHECKPOINT_DIR_WARNING, module=r"lightning\.pytorch\.callbacks\.model_checkpoint")
        for name in NOISY_LOGGERS:
            logging.getLogger(name).setLevel(logging.WARNING)
        try:
            yield
        finally:
            for name, level in levels.items():
                logging.getLogger(name).setLevel(level)
