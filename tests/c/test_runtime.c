/* C tests of the hand-written runtime (run by ctest). */
#include <math.h>
#include <stdio.h>
#include <string.h>

#include "nhmpc_runtime.h"

static int failures = 0;
#define CHECK(cond) do { if (!(cond)) { fprintf(stderr, "%s:%d: CHECK(%s) failed\n", __FILE__, __LINE__, #cond); ++failures; } } while (0)

int main(void)
{
    /* every documented IPOPT return code maps to a documented status */
    static const int codes[] = {0, 1, 2, 3, 4, 5, 6, -1, -2, -3, -4, -5, -10, -11, -12, -13, -100, -101, -102, -199};
    double v[3] = {1.0, 2.0, 3.0};
    unsigned i;
    for (i = 0; i < sizeof codes / sizeof codes[0]; ++i) {
        int s = nhmpc_status_from_ipopt(codes[i]);
        CHECK(strcmp(nhmpc_status_name(s), "unknown") != 0);
    }
    CHECK(nhmpc_status_from_ipopt(0) == NHMPC_OK);
    CHECK(nhmpc_status_from_ipopt(1) == NHMPC_OK_ACCEPTABLE);
    CHECK(nhmpc_status_from_ipopt(2) == NHMPC_INFEASIBLE);
    CHECK(nhmpc_status_from_ipopt(-1) == NHMPC_MAX_ITER);
    CHECK(nhmpc_status_from_ipopt(-4) == NHMPC_MAX_CPU_TIME);
    CHECK(nhmpc_status_from_ipopt(-13) == NHMPC_NUMERIC_ERROR);
    CHECK(nhmpc_status_from_ipopt(12345) == NHMPC_INTERNAL_ERROR);
    CHECK(strcmp(nhmpc_status_name(-77), "unknown") == 0);
    CHECK(nhmpc_clip(5.0, -1.0, 1.0) == 1.0);
    CHECK(nhmpc_clip(-5.0, -1.0, 1.0) == -1.0);
    CHECK(nhmpc_clip(NAN, -1.0, 1.0) == 0.0);
    CHECK(nhmpc_clip(NAN, 2.0, 3.0) == 2.0);
    CHECK(nhmpc_all_finite(v, 3));
    v[1] = INFINITY;
    CHECK(!nhmpc_all_finite(v, 3));
    CHECK(nhmpc_wall_time() > 0.0);
    if (failures == 0) printf("runtime: all checks passed\n");
    return failures != 0;
}
