"""Work units and running a stage: the public names, gathered from where they live.

* :mod:`datagen.workunit`: the unit (:class:`Unit`, :class:`SkipUnit`), its seeds and running one
  unit in any process;
* :mod:`datagen.runner`: the driver (:func:`run_stage`, the output lock, the resume check, the
  summary);
* :mod:`datagen.fileio`: atomic outputs, JSON, checksums and the manifest's JSON lines.

Stages and user code may import these names from here. Library modules import
:mod:`datagen.fileio` (or :mod:`datagen.workunit`) directly, never this module or the runner.
"""

from __future__ import annotations

from datagen.fileio import (
    Manifest,
    atomic_output,
    check_against_manifest,
    mismatch_problem,
    output_digest,
    sha256_file,
    write_json_atomic,
)
from datagen.runner import (
    ADDS_UNITS_ONLY,
    HOST,
    OUTPUT_SECTIONS,
    OutputLock,
    OutputLocked,
    Summary,
    check_output,
    check_same_config,
    config_changes,
    pid_alive,
    run_stage,
    save_resolved_config,
)
from datagen.workunit import (
    SkipUnit,
    Unit,
    execute_unit,
    function_ref,
    resolve_function,
    result_path,
    seed_sequence,
    unit_rng,
    unit_seed,
)

__all__ = [
    "ADDS_UNITS_ONLY",
    "HOST",
    "OUTPUT_SECTIONS",
    "Manifest",
    "OutputLock",
    "OutputLocked",
    "SkipUnit",
    "Summary",
    "Unit",
    "atomic_output",
    "check_against_manifest",
    "check_output",
    "check_same_config",
    "config_changes",
    "execute_unit",
    "function_ref",
    "mismatch_problem",
    "output_digest",
    "pid_alive",
    "resolve_function",
    "result_path",
    "run_stage",
    "save_resolved_config",
    "seed_sequence",
    "sha256_file",
    "unit_rng",
    "unit_seed",
    "write_json_atomic",
]
