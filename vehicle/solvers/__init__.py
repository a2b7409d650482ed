"""How the vehicle's optimisation problems are solved, whatever they model.

``options`` the one builder of the CasADi NLP solvers' options (the MPC and both MHEs); ``cache`` the
compiled solvers (C built once by gcc, cached on disk); ``capped`` solver calls timed in thread CPU
time, in a worker thread under a CPU cap when one is set; ``buffered`` CasADi Functions called on
numpy buffers.
"""
