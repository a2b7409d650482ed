"""The vehicle's controllers: the outer loop that turns the estimated pose and the virtual target γ into
commanded speeds u_d = (u, r), and the inner loop that turns u_d into thrust τ (docs/model.md, FLC, MPC
and inner loop).

``flc`` the feedback-linearising reference law and its FLC outer loop; ``mpc`` the receding-horizon
outer loop (MPC, L-MPC, L-MPC-VT): ``ocp`` its optimal control problem, built once (``separation`` the
rows that keep the neighbours' shared plans away), ``runner`` its NLP solver instances and status
codes, ``rti`` the real-time iteration, the other kind of instance; ``inner`` the inner loop (4.43).
"""
