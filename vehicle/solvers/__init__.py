"""How the vehicle's optimisation problems are solved, whatever they model.

``cache`` the compiled solvers (C built once by gcc, cached on disk); ``buffered`` CasADi Functions
called on numpy buffers.
"""
