"""The benchmark tasks and the seam for a user's own: env, network sizes, HOCBF, outcomes."""

from ._task import TASKS as TASKS
from ._task import Task as Task
from ._task import get_task as get_task
from ._task import register_task as register_task
