"""What is made of runs: figures and metrics, the check table, studies, fault rehearsals."""
