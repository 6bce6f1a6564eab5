"""The Python twins of the compiled code: readable, slow, kept as oracles for the tests.

They are the implementations the compiled ones (`bus.compiled`, `cosim.step`) replaced, rule for
rule: the bus model (`timing.BusScheduler`, `network.BusNetwork`), the weight transport and its
erasure code (`weights`, `fec`), the controller node (`node`), the plant bridge (`bridge`), the
fault manipulator (`faults`) and the lockstep co-simulation built from them (`engine`, `clocks`,
`network_clock`, `assembly`). Tests hold the compiled code to them bit for bit. Nothing outside
tests/ imports them.
"""
