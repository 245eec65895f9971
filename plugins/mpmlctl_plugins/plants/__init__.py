"""Plant plugins: ideal (CasADi RK4), pybullet, dynamixel."""
