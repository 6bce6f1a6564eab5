"""FMI-LS-BUS FMUs in C: WMRCanBus (a CAN / CAN FD Bus Simulation FMU for N Network FMUs, with the
timing rules of bus/timing.py) and WMRCanNode (an example Network FMU sending a fixed schedule).

``build_bus``, ``build_node``, ``write_example``, ``validate`` are in lsbus_fmus.build; docs/lsbus.md
says how to run them in an fmu-manipulation-toolbox container with fmpy.
"""
