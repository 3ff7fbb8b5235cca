"""robosuite tasks: the composable arm family and the standard ``rs/<Env>`` tasks."""
