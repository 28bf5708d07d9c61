"""The real arm behind the arm contract, the safety layer, the real-time loop, observation sources, LeRobot datasets in and out; imports only protocol."""
