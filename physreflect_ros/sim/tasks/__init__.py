"""The five tasks of the paper's experiments, by name."""

from __future__ import annotations

from physreflect_ros.sim.tasks.base import Task
from physreflect_ros.sim.tasks.drawer_cycle import DrawerCycle
from physreflect_ros.sim.tasks.lid_open import LidOpen
from physreflect_ros.sim.tasks.part_assembly import PartAssembly
from physreflect_ros.sim.tasks.shelf_insert import ShelfInsert
from physreflect_ros.sim.tasks.table_busy import TableBusy

TASKS: dict[str, type[Task]] = {
    "table_busy": TableBusy,
    "drawer_cycle": DrawerCycle,
    "lid_open": LidOpen,
    "shelf_insert": ShelfInsert,
    "part_assembly": PartAssembly,
}
