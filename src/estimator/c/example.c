/* Example: evaluate the exported NLP at a point and print the objective, its gradient and the
 * constraints as JSON.
 *
 *   ./example problem.bin x.bin p.bin > out.json
 *
 * x.bin / p.bin: raw little-endian float64 arrays of n_x and n_p values (manifest.json). */
#include <stdio.h>
#include <stdlib.h>

#include "gnssmocap_nlp.h"

static double *read_vec(const char *path, long long n) {
    FILE *fh = fopen(path, "rb");
    double *v = (double *)malloc(sizeof(double) * (size_t)(n > 0 ? n : 1));
    if (!fh || (n > 0 && fread(v, sizeof(double), (size_t)n, fh) != (size_t)n)) {
        fprintf(stderr, "example: %s: cannot read %lld float64 values\n", path, n);
        exit(2);
    }
    fclose(fh);
    return v;
}

int main(int argc, char **argv) {
    gm_nlp *nlp;
    double *x, *p, *grad, *g, f;
    long long i, n_x, n_g;
    if (argc != 4) {
        fprintf(stderr, "usage: %s problem.bin x.bin p.bin\n", argv[0]);
        return 2;
    }
    nlp = gm_nlp_load(argv[1]);
    if (!nlp) {
        fprintf(stderr, "example: %s\n", gm_last_error());
        return 2;
    }
    n_x = gm_n_x(nlp);
    n_g = gm_n_g(nlp);
    x = read_vec(argv[2], n_x);
    p = read_vec(argv[3], gm_n_p(nlp));
    grad = (double *)malloc(sizeof(double) * (size_t)n_x);
    g = (double *)malloc(sizeof(double) * (size_t)(n_g > 0 ? n_g : 1));
    if (gm_gradient(nlp, x, p, &f, grad) || gm_constraints(nlp, x, p, g)) {
        fprintf(stderr, "example: evaluation failed\n");
        return 1;
    }
    printf("{\"n_x\": %lld, \"n_g\": %lld, \"f\": %.17g,\n \"grad\": [", n_x, n_g, f);
    for (i = 0; i < n_x; ++i) printf("%s%.17g", i ? ", " : "", grad[i]);
    printf("],\n \"g\": [");
    for (i = 0; i < n_g; ++i) printf("%s%.17g", i ? ", " : "", g[i]);
    printf("]}\n");
    gm_nlp_free(nlp);
    free(x); free(p); free(grad); free(g);
    return 0;
}
