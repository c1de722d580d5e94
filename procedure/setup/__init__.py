"""What every room of the procedure speaks: the run's configuration (config), the steps a plan
yields and the points they measure (steps), the journal on disk (journal), the cell's fixed
monuments (monuments). Imports nothing else of the procedure."""
