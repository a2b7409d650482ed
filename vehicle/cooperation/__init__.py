"""What a vehicle shares with its neighbours through the channel (docs/model.md, cooperation).

``consensus`` the consensus on the path parameters γ with event-triggered γ packets (thesis ch. 5);
``collision`` the neighbours' shared plans and the trigger that sends the own plan (collision
avoidance; the separation rows they feed are in ``vehicle/control``).
"""
