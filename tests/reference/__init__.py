"""Numpy specifications of the compiled (numba) kernels, one module per kernel module.

Convention: `tests/reference/<kernel module>_spec.py` holds, for each kernel of that module, a
numpy function with the kernel's inputs that returns its outputs (the equation in its docstring);
tests/test_kernel_specs.py holds every kernel to its spec in one parametrised table. The specs
live under tests/ and not beside the kernels because they are test-only code: no production
module can import them (tests/ is not part of the installed distribution), so "no production path
depends on a spec" holds by construction, and a deployed node carries none of them.
"""
