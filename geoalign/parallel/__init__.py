"""Where a stage's independent tasks run: in this process, a local process pool, or Ray.

A stage hands an ``Executor`` its large shared inputs once (``share``) and a module-level task
function with small picklable items (``imap``); results come back as they finish, each with its
item's index, so the stage can checkpoint them at once and still assemble them in item order.
See docs/scale.md.
"""

from geoalign.parallel.base import Executor
from geoalign.parallel.config import ExecutorConfig, machine_cores
from geoalign.parallel.executor import open_executor, run_ordered, using
from geoalign.parallel.shared import Shared

__all__ = ["Executor", "ExecutorConfig", "Shared", "machine_cores", "open_executor", "run_ordered", "using"]
