"""visualize: Rerun visualisation of live and recorded microforce sessions."""
