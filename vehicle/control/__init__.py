"""The vehicle's controllers: the outer loop that turns the estimated pose and the virtual target γ into
commanded speeds u_d = (u, r), and the inner loop that turns u_d into thrust τ (docs/model.md, FLC, MPC
and inner loop).

``flc`` the feedback-linearising reference law and its FLC outer loop; ``mpc`` the receding-horizon
outer loop (MPC, L-MPC, L-MPC-VT) and its solver instances; ``rti`` the real-time iteration, one of
those instances; ``inner`` the inner loop (4.43).
"""
