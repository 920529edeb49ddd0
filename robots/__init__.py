"""Robot descriptions shipped with the MECo-WAM suite."""
