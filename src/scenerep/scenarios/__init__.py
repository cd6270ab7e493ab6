"""The paper's scenarios (and the small test tasks) as simulator-neutral specs."""
