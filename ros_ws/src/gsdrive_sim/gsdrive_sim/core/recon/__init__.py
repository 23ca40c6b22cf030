"""3DGS reconstruction of Gaussian scenes from driving logs (episode MCAPs)."""
