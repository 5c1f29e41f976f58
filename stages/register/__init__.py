"""register: block matching between neighbouring frames and the global transform it implies."""
