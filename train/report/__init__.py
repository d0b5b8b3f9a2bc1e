"""Pictures and pages: the report writer, the evaluation report and the OpenGL-free mesh viewer."""
