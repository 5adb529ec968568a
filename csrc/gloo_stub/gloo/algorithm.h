// Minimal stand-in for gloo's algorithm.h (see context.h).
#pragma once
#include <gloo/context.h>
