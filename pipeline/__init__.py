"""Entry points for `luigi --module pipeline <Task> --scene <name>`.

MapScene builds a scene's map (ingest up to Stage-2 training); the stage tasks are re-exported
so that any one of them can be run or inspected on its own.
"""

from tasks.ingest import IngestScene

__all__ = ["IngestScene"]
