// Minimal stand-in for gloo's common/error.h (see ../context.h).
#pragma once
