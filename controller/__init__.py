"""The paper's cooperative learning controller: pure numerics, no bus, no FMU."""
